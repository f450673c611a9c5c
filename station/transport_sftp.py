"""A Transport over SFTP with paramiko: key auth, pinned host key (RejectPolicy), fsync@openssh.com."""

from __future__ import annotations

import contextlib
import functools
import stat
from collections.abc import Callable
from typing import Any, TypeVar, cast

import paramiko
from paramiko.sftp import CMD_EXTENDED

from shared.config.station import SftpTransportConfig
from station.transport import RemoteWriter, Transport, TransportError

F = TypeVar("F", bound=Callable[..., Any])


def _wrap(func: F) -> F:
    """Map link-level failures to TransportError; keep FileNotFoundError for 'missing'."""

    @functools.wraps(func)
    def inner(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except FileNotFoundError:
            raise
        except TransportError:
            raise
        except (EOFError, paramiko.SSHException, OSError) as exc:
            cfg = getattr(args[0], "cfg", None) if args else None
            where = f"sftp to {cfg.host}" if cfg is not None else "sftp (server side)"
            raise TransportError(f"{where}: {type(exc).__name__}: {exc}") from exc

    return cast(F, inner)


MAX_IN_FLIGHT = 2  # unacknowledged 32 KiB writes: bounds what a link cut can waste


class _SftpWriter(RemoteWriter):
    """Pipelined writes, but never more than MAX_IN_FLIGHT unacknowledged (paramiko would allow ~100)."""

    def __init__(self, sftp: paramiko.SFTPClient, path: str, offset: int) -> None:
        self._sftp = sftp
        try:
            self._file = sftp.open(path, "r+b")
        except FileNotFoundError:
            self._file = sftp.open(path, "w+b")
        self._file.set_pipelined(True)
        self._file.seek(offset)

    @_wrap
    def write(self, data: bytes) -> None:
        self._file.write(data)
        self._file.flush()
        pending = self._file._reqs  # type: ignore[attr-defined]
        while len(pending) > MAX_IN_FLIGHT:
            self._sftp._read_response(pending.popleft())  # type: ignore[attr-defined]

    @_wrap
    def fsync(self) -> None:
        self._file.flush()
        # paramiko has no fsync(); the OpenSSH extension takes the open handle (PLATFORM-NOTES).
        self._sftp._request(  # type: ignore[attr-defined]
            CMD_EXTENDED, "fsync@openssh.com", self._file.handle)

    @_wrap
    def close(self) -> None:
        self._file.close()


class SftpTransport(Transport):
    """Inbox = remote_dir on an OpenSSH server (usually a chroot with internal-sftp)."""

    name = "sftp"

    def __init__(self, cfg: SftpTransportConfig) -> None:
        self.cfg = cfg
        self._client: paramiko.SSHClient | None = None
        self._sftp: paramiko.SFTPClient | None = None

    @property
    def sftp(self) -> paramiko.SFTPClient:
        """The open SFTP session."""
        if self._sftp is None:
            raise TransportError("sftp: not connected")
        return self._sftp

    def _path(self, path: str) -> str:
        base = self.cfg.remote_dir.rstrip("/") or "/"
        return path if base == "." else f"{base}/{path}"

    @_wrap
    def connect(self) -> None:
        if self._sftp is not None:
            return
        client = paramiko.SSHClient()
        client.load_host_keys(self.cfg.known_hosts_file)
        client.set_missing_host_key_policy(paramiko.RejectPolicy())
        try:
            client.connect(
                self.cfg.host, port=self.cfg.port, username=self.cfg.username, key_filename=self.cfg.key_file,
                look_for_keys=False, allow_agent=False, timeout=self.cfg.timeout_s,
                banner_timeout=self.cfg.timeout_s, auth_timeout=self.cfg.timeout_s,
            )
        except paramiko.BadHostKeyException as exc:
            client.close()
            raise TransportError(f"sftp: host key of {self.cfg.host} does not match the pinned key") from exc
        except paramiko.SSHException as exc:
            client.close()
            raise TransportError(f"sftp: cannot connect to {self.cfg.host}:{self.cfg.port}: {exc}") from exc
        except BaseException:
            client.close()
            raise
        transport = client.get_transport()
        if transport is not None:
            transport.set_keepalive(30)
        sftp = client.open_sftp()
        sftp.get_channel().settimeout(self.cfg.timeout_s)  # type: ignore[union-attr]
        self._client, self._sftp = client, sftp

    def close(self) -> None:
        for thing in (self._sftp, self._client):
            if thing is not None:
                with contextlib.suppress(Exception):  # closing a dead link may fail; nothing to do
                    thing.close()
        self._sftp = self._client = None

    @_wrap
    def size(self, path: str) -> int | None:
        try:
            return self.sftp.stat(self._path(path)).st_size
        except FileNotFoundError:
            return None

    @_wrap
    def read(self, path: str, offset: int, length: int) -> bytes:
        with self.sftp.open(self._path(path), "rb") as handle:
            handle.seek(offset)
            return handle.read(length)

    @_wrap
    def open_write(self, path: str, offset: int) -> RemoteWriter:
        return _SftpWriter(self.sftp, self._path(path), offset)

    @_wrap
    def truncate(self, path: str, size: int) -> None:
        self.sftp.truncate(self._path(path), size)

    @_wrap
    def rename(self, src: str, dst: str) -> None:
        self.sftp.posix_rename(self._path(src), self._path(dst))

    @_wrap
    def remove(self, path: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.sftp.remove(self._path(path))

    @_wrap
    def read_small(self, path: str) -> bytes | None:
        try:
            with self.sftp.open(self._path(path), "rb") as handle:
                return handle.read()
        except FileNotFoundError:
            return None

    @_wrap
    def listdir(self, path: str) -> list[str]:
        try:
            return sorted(self.sftp.listdir(self._path(path)))
        except FileNotFoundError:
            return []

    @_wrap
    def makedirs(self, path: str) -> None:
        current = ""
        for part in [p for p in path.split("/") if p]:
            current = f"{current}/{part}" if current else part
            try:
                if stat.S_ISDIR(self.sftp.stat(self._path(current)).st_mode or 0):
                    continue
            except FileNotFoundError:
                self.sftp.mkdir(self._path(current))
