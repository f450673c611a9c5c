"""A Transport onto a local folder (demo without sshd, a mounted share); same semantics as SFTP."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from shared.fsutil import fsync_dir
from station.transport import RemoteWriter, Transport, TransportError


class _FolderWriter(RemoteWriter):
    def __init__(self, path: Path, offset: int) -> None:
        self._path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
        os.lseek(self._fd, offset, os.SEEK_SET)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        try:
            while view:
                done = os.write(self._fd, view)
                view = view[done:]
        except OSError as exc:  # name the inbox: a full inbox is not a full spool
            raise TransportError(f"inbox file {self._path}: {exc.strerror or exc}") from exc

    def fsync(self) -> None:
        try:
            os.fsync(self._fd)
        except OSError as exc:
            raise TransportError(f"inbox file {self._path}: {exc.strerror or exc}") from exc

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class FolderTransport(Transport):
    """Inbox = a local folder."""

    name = "folder"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def _p(self, path: str) -> Path:
        parts = [p for p in path.split("/") if p not in ("", ".")]
        if any(p == ".." for p in parts):
            raise TransportError(f"refusing path {path!r}")
        return self.root.joinpath(*parts)

    def connect(self) -> None:
        if not self.root.is_dir():
            raise TransportError(f"inbox folder {self.root} does not exist")

    def close(self) -> None:
        pass

    def size(self, path: str) -> int | None:
        try:
            return self._p(path).stat().st_size
        except FileNotFoundError:
            return None

    def read(self, path: str, offset: int, length: int) -> bytes:
        with open(self._p(path), "rb") as handle:
            handle.seek(offset)
            return handle.read(length)

    def open_write(self, path: str, offset: int) -> RemoteWriter:
        return _FolderWriter(self._p(path), offset)

    def truncate(self, path: str, size: int) -> None:
        os.truncate(self._p(path), size)

    def rename(self, src: str, dst: str) -> None:
        target = self._p(dst)
        os.replace(self._p(src), target)
        fsync_dir(target.parent)

    def remove(self, path: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self._p(path).unlink()

    def read_small(self, path: str) -> bytes | None:
        try:
            return self._p(path).read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            return None

    def listdir(self, path: str) -> list[str]:
        with contextlib.suppress(FileNotFoundError, NotADirectoryError):
            return sorted(os.listdir(self._p(path)))
        return []

    def makedirs(self, path: str) -> None:
        self._p(path).mkdir(parents=True, exist_ok=True)
