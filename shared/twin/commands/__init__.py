"""One module per `slopewatch twin` command."""
