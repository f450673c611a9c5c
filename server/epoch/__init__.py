"""The epoch service: load an epoch's inputs, call the pipeline stages, write products, return typed results."""
