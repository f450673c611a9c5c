"""One module per `slopewatch server` command."""
