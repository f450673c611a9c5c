"""Processing: the durable epoch queue, the stage registry and the worker processes."""
