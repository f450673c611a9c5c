"""The command-line groups of the server distribution: `slopewatch server ...` and `slopewatch pipeline ...`."""
