"""hardware sensors interfaces and adapters."""
