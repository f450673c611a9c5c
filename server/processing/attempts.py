"""Per-attempt product folders: stages write into the attempt's folder, a fenced commit renames into place.

The attempt folder products/epoch-000123.attempt-TOKEN/ sits beside the epoch's folder (same depth, so the
relative paths in epoch.json are the same) and starts as a hard-linked copy of what is committed there.
After each stage, inside the transaction that checked the lease, promote() hard-links each top-level entry
of the attempt folder to a hidden name and renames it over the epoch's entry: the epoch's folder only ever
holds committed results, a late worker's files never reach it. Stages must replace files (write a new file,
rename; or rebuild their folder), as every writer here does, never rewrite a file in place.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from shared.fsutil import fsync_dir


def attempt_dir(final: Path, token: str) -> Path:
    """The folder one attempt (lease token) of an epoch works in, beside the epoch's folder."""
    return final.with_name(f"{final.name}.attempt-{token}")


def link_tree(source: Path, target: Path) -> None:
    """Copy a file or folder as hard links (new names for the same, never rewritten, files)."""
    if source.is_dir() and not source.is_symlink():
        shutil.copytree(source, target, copy_function=os.link, symlinks=True)
    else:
        os.link(source, target, follow_symlinks=False)


def start_attempt(final: Path, token: str) -> Path:
    """A fresh attempt folder holding what the epoch has committed so far."""
    attempt = attempt_dir(final, token)
    for stale in [*final.parent.glob(f"{final.name}.attempt-*"), *final.glob(f".{final.name}.attempt-*")]:
        discard(stale)  # left by a killed attempt (this one holds the lease now: the old one cannot commit)
    if final.is_dir():
        link_tree(final, attempt)
    else:
        attempt.mkdir(parents=True)
    return attempt


def in_final(path: Path, attempt: Path, final: Path) -> Path:
    """Where a file an attempt wrote lives once promoted."""
    return final / path.resolve().relative_to(attempt.resolve())


def promote(attempt: Path, final: Path) -> list[str]:
    """Put every top-level entry of the attempt folder in place in the epoch's folder; the names."""
    final.mkdir(parents=True, exist_ok=True)
    moved = []
    for entry in sorted(attempt.iterdir()):
        target = final / entry.name
        if not entry.is_dir() and target.exists() and os.path.samefile(entry, target):
            continue  # committed before, untouched since (rename would leave a second name behind)
        staged = final / f".{attempt.name}.{entry.name}"
        discard(staged)
        link_tree(entry, staged)
        if target.is_dir() and not target.is_symlink():
            old = final / f".{attempt.name}.old.{entry.name}"
            os.rename(target, old)
            os.rename(staged, target)
            shutil.rmtree(old)
        else:
            os.replace(staged, target)
        moved.append(entry.name)
    fsync_dir(final)
    return moved


def discard(path: Path) -> None:
    """Remove an attempt folder or a staged entry, if there."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
