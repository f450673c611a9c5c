"""Safe writes: the final name holds the old file or the whole new one, never a part."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from shared.fsutil import atomic_write_bytes, atomic_writer, sha256_file


def test_write_replaces_whole_file(tmp_path: Path) -> None:
    target = tmp_path / "a.bin"
    atomic_write_bytes(target, b"old")
    atomic_write_bytes(target, b"new contents")
    assert target.read_bytes() == b"new contents"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_failure_keeps_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "a.bin"
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError), atomic_writer(target) as handle:
        handle.write(b"half")
        raise RuntimeError("cut")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_sha256_matches_hashlib(tmp_path: Path) -> None:
    data = bytes(range(256)) * 5000
    (tmp_path / "f").write_bytes(data)
    assert sha256_file(tmp_path / "f", chunk_bytes=1000) == hashlib.sha256(data).hexdigest()


def _exdev_on_rename(monkeypatch: pytest.MonkeyPatch, sources: set[str]) -> list[str]:
    """os.rename fails with EXDEV (as between two filesystems) whenever it moves one of `sources`."""
    import errno
    import os

    real = os.rename
    seen: list[str] = []

    def rename(src: str | Path, dst: str | Path) -> None:
        if str(src) in sources:
            seen.append(str(src))
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    return seen


def test_move_across_filesystems_copies_syncs_renames_unlinks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from shared.fsutil import move_path

    src_dir, dst_dir = tmp_path / "inbox", tmp_path / "store"
    src_dir.mkdir()
    dst_dir.mkdir()
    (src_dir / "a.jpg").write_bytes(b"picture bytes")
    (src_dir / "link").symlink_to("/etc/passwd")
    (src_dir / "sub").mkdir()
    (src_dir / "sub" / "x.txt").write_text("x")
    names = {str(src_dir / n) for n in ("a.jpg", "link", "sub")}
    seen = _exdev_on_rename(monkeypatch, names)
    for name in ("a.jpg", "link", "sub"):
        move_path(src_dir / name, dst_dir / name)
    assert sorted(seen) == sorted(names)
    assert os.listdir(src_dir) == []
    assert (dst_dir / "a.jpg").read_bytes() == b"picture bytes"
    assert os.readlink(dst_dir / "link") == "/etc/passwd"  # copied as a link, never followed
    assert (dst_dir / "sub" / "x.txt").read_text() == "x"
    assert sorted(os.listdir(dst_dir)) == ["a.jpg", "link", "sub"]  # no temp names left


def test_cross_filesystem_move_cut_short_is_finished_by_a_rerun(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from shared.fsutil import move_path

    src, dst = tmp_path / "a.jpg", tmp_path / "q" / "a.jpg"
    dst.parent.mkdir()
    src.write_bytes(b"abc")
    dst.write_bytes(b"abc")  # the previous pass renamed its copy into place, then died before the unlink
    _exdev_on_rename(monkeypatch, {str(src)})
    move_path(src, dst)
    assert not src.exists() and dst.read_bytes() == b"abc"
    src.write_bytes(b"other bytes")  # a different file at the target is replaced, like rename does
    move_path(src, dst)
    assert not src.exists() and dst.read_bytes() == b"other bytes"


def test_cross_filesystem_move_failing_midway_keeps_the_source(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from shared import fsutil

    src, dst = tmp_path / "a.jpg", tmp_path / "q" / "a.jpg"
    dst.parent.mkdir()
    src.write_bytes(b"abc")
    _exdev_on_rename(monkeypatch, {str(src)})

    def full(_src: object, _dst: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fsutil, "_copy_file_synced", full)
    with pytest.raises(OSError, match="No space"):
        fsutil.move_path(src, dst)
    assert src.read_bytes() == b"abc" and os.listdir(dst.parent) == []
