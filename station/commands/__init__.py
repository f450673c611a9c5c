"""One module per `slopewatch station` command."""
