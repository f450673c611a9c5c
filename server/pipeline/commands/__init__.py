"""One module per `slopewatch pipeline` command."""
