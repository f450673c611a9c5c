"""Safe file writes (temp file in the same folder, write, fsync, rename, fsync the folder) and safe moves."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def fsync_dir(path: str | Path) -> None:
    """Make a rename or unlink inside a folder durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_writer(path: str | Path) -> Iterator[BinaryIO]:
    """Open a temp file beside path; on success it is fsynced and renamed over path, on error removed."""
    final = Path(path)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    handle = open(tmp, "wb")  # noqa: SIM115 - closed below on every path
    try:
        yield handle
        handle.flush()
        os.fsync(handle.fileno())
        handle.close()
        os.replace(tmp, final)
        fsync_dir(final.parent)
    except BaseException:
        handle.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write bytes to path so that path is either the old file or the whole new one."""
    with atomic_writer(path) as handle:
        handle.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 text to path atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Lower-case hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def move_path(source: str | Path, target: str | Path) -> None:
    """Move a file, symlink or folder to target, across filesystems too, never losing it midway.

    Within one filesystem this is one rename. Where rename fails with EXDEV (the inbox on another
    filesystem than the data dir), the entry is copied beside the target under a temp name (files
    fsynced, symlinks copied as links, never followed), renamed into place, the folder fsynced, and only
    then the source removed. Idempotent: a move cut short after its rename finds the same target in place
    and only removes the source. Like rename, a different file at target is replaced.
    """
    src, dst = Path(source), Path(target)
    try:
        os.rename(src, dst)
        return
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise
    st = os.lstat(src)
    if not (os.path.lexists(dst) and _same_entry(src, dst, st)):
        tmp = dst.with_name(f".{dst.name}.move-{os.getpid()}")
        _remove_entry(tmp)
        try:
            _copy_entry(src, tmp, st)
            os.rename(tmp, dst)
        except BaseException:
            _remove_entry(tmp)
            raise
        fsync_dir(dst.parent)
    _remove_entry(src)
    fsync_dir(src.parent)


def _copy_entry(src: Path, dst: Path, st: os.stat_result) -> None:
    if stat.S_ISLNK(st.st_mode):
        os.symlink(os.readlink(src), dst)
    elif stat.S_ISDIR(st.st_mode):
        shutil.copytree(src, dst, symlinks=True, copy_function=_copy_file_synced)
        for folder, _dirs, _files in os.walk(dst):
            fsync_dir(folder)
    elif stat.S_ISREG(st.st_mode):
        _copy_file_synced(src, dst)
    else:
        raise OSError(errno.EINVAL, f"{src} is neither a file, a folder nor a symlink: not moved across filesystems")


def _copy_file_synced(src: str | Path, dst: str | Path) -> None:
    with open(src, "rb") as inp, open(dst, "xb") as out:
        shutil.copyfileobj(inp, out, 1 << 20)
        out.flush()
        os.fsync(out.fileno())
    shutil.copystat(src, dst)


def _same_entry(src: Path, dst: Path, st: os.stat_result) -> bool:
    """True when dst already holds what src holds (a move that was cut short after its rename)."""
    dst_st = os.lstat(dst)
    if stat.S_IFMT(st.st_mode) != stat.S_IFMT(dst_st.st_mode):
        return False
    if stat.S_ISLNK(st.st_mode):
        return os.readlink(src) == os.readlink(dst)
    if stat.S_ISREG(st.st_mode):
        return st.st_size == dst_st.st_size and sha256_file(src) == sha256_file(dst)
    if stat.S_ISDIR(st.st_mode):
        return sorted(os.listdir(src)) == sorted(os.listdir(dst)) and all(
            _same_entry(src / name, dst / name, os.lstat(src / name)) for name in os.listdir(src))
    return False


def _remove_entry(path: Path) -> None:
    if not os.path.lexists(path):
        return
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path)
    else:
        os.unlink(path)
