"""The Transport interface: a few file primitives on the station's inbox (SFTP or a local folder)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from types import TracebackType


class TransportError(OSError):
    """The link or the remote side failed; the upload is retried later."""


class RemoteWriter(ABC):
    """An open remote file positioned for writing."""

    @abstractmethod
    def write(self, data: bytes) -> None:
        """Append bytes at the current position."""

    @abstractmethod
    def fsync(self) -> None:
        """Make the written bytes durable on the remote side."""

    @abstractmethod
    def close(self) -> None:
        """Close the handle."""


class Transport(ABC):
    """File primitives relative to the inbox root; every path uses '/' separators."""

    name = "transport"

    @abstractmethod
    def connect(self) -> None:
        """Open the link (idempotent)."""

    @abstractmethod
    def close(self) -> None:
        """Close the link."""

    @abstractmethod
    def size(self, path: str) -> int | None:
        """Size of a remote file, or None when it does not exist."""

    @abstractmethod
    def read(self, path: str, offset: int, length: int) -> bytes:
        """Read up to length bytes at offset."""

    @abstractmethod
    def open_write(self, path: str, offset: int) -> RemoteWriter:
        """Open (creating if needed, never truncating) and position at offset."""

    @abstractmethod
    def truncate(self, path: str, size: int) -> None:
        """Cut a remote file to size bytes."""

    @abstractmethod
    def rename(self, src: str, dst: str) -> None:
        """Atomically rename, replacing dst (posix-rename semantics)."""

    @abstractmethod
    def remove(self, path: str) -> None:
        """Delete a remote file if it exists."""

    @abstractmethod
    def read_small(self, path: str) -> bytes | None:
        """Whole content of a small file, or None when missing."""

    @abstractmethod
    def listdir(self, path: str) -> list[str]:
        """Names in a remote folder (empty when missing)."""

    @abstractmethod
    def makedirs(self, path: str) -> None:
        """Create a remote folder and its parents when missing."""

    def __enter__(self) -> Transport:
        self.connect()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
