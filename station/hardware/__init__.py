"""hardware interfaces and adapters."""
