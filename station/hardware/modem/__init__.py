"""hardware modem interfaces and adapters."""
