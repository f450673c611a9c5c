"""hardware camera interfaces and adapters."""
