"""Errors shared by every part of slopewatch."""


class SlopewatchError(Exception):
    """A failure with a message meant for the operator; the CLI prints it and exits non-zero."""


class FormatError(SlopewatchError):
    """A file or message is malformed, or written by a newer version than this reader."""

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        super().__init__(f"{source}: field '{field}': {problem}")
