"""An epoch's folder and the typed inputs of the epoch service: pictures, the reference epoch.

An epoch folder (the server's products/epoch-NNNNNN/, or the --out of `slopewatch pipeline epoch`) holds:

    epoch.json       format, version, site, time, the pictures (paths relative to this folder), the
                     cameras' site file of this epoch and the reference it was compared with
    pictures/        copies of the pictures (`pipeline epoch`; the server points into its archive instead)
    stabilised/      site.toml: the site with each camera's orientation corrected by its box rotation
    surface/         the surface folder (server/epoch/surface_folder.py)
    change/          the comparison with the reference (difference, change mask, vectors, virtual points)

A *reference folder* is an epoch folder with epoch.json, its pictures and surface/: the pictures are what
later epochs are stabilised against, surface/ gives the slope frame, the grid and the search band, and its
cameras are those of stabilised/site.toml when it has one (an epoch promoted after others), else the site's.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from server.epoch.refusals import EpochRefused
from shared.config.loader import load_config
from shared.config.site import SiteConfig
from shared.errors import FormatError, SlopewatchError
from shared.fsutil import atomic_write_text
from shared.versions import document_version

EPOCH_FORMAT = "slopewatch-epoch"
EPOCH_FORMAT_VERSION = 1
MANIFEST = "epoch.json"
PICTURES_DIR = "pictures"
STABILISED_DIR = "stabilised"
SURFACE_DIR = "surface"
CHANGE_DIR = "change"
SITE_FILE = "site.toml"


@dataclass(frozen=True)
class EpochPictures:
    """One epoch's pictures by camera key, and when they were taken (None: unknown)."""

    files: Mapping[str, Path]
    time_utc: datetime | None = None

    def pair(self, left: str, right: str) -> tuple[Path, Path]:
        """The left and right pictures; an incomplete pair is a refusal."""
        missing = [k for k in (left, right) if k not in self.files]
        if missing:
            raise EpochRefused(f"incomplete pair: no picture of camera {', '.join(map(repr, missing))} "
                               f"(have {sorted(self.files)})", "incomplete_pair")
        return self.files[left], self.files[right]


@dataclass(frozen=True)
class ReferenceEpoch:
    """The epoch later ones are compared with: its pictures, its cameras (orientation) and its surface."""

    folder: Path
    pictures: EpochPictures
    site: SiteConfig
    epoch_id: int | None = None

    @property
    def surface_dir(self) -> Path:
        """Its surface folder."""
        return self.folder / SURFACE_DIR


def cameras_site_file(folder: Path) -> Path | None:
    """stabilised/site.toml of an epoch folder, if the epoch was stabilised."""
    path = folder / STABILISED_DIR / SITE_FILE
    return path if path.is_file() else None


def cameras_site(folder: Path, site: SiteConfig) -> SiteConfig:
    """The site with this epoch's camera orientations (stabilised/site.toml, else the installation's)."""
    path = cameras_site_file(folder)
    return site if path is None else load_epoch_site(path, site)


def load_epoch_site(path: Path, site: SiteConfig, label: str = "") -> SiteConfig:
    """An epoch's own site.toml (its corrected orientations), refused when it is another site's."""
    epoch_site = load_config(path, SiteConfig)
    if epoch_site.site_id != site.site_id:
        raise SlopewatchError(f"{label}{path}: site {epoch_site.site_id!r}, not {site.site_id!r}")
    return epoch_site


def _time_text(t: datetime | None) -> str | None:
    return None if t is None else t.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def write_manifest(folder: Path, site_id: str, pictures: EpochPictures, *, epoch_id: int | None = None,
                   reference: ReferenceEpoch | None = None, extra: Mapping[str, Any] | None = None) -> Path:
    """Write epoch.json (atomically) naming the pictures relative to the folder."""
    doc: dict[str, Any] = {
        "format": EPOCH_FORMAT, "format_version": EPOCH_FORMAT_VERSION, "site_id": site_id, "epoch_id": epoch_id,
        "time_utc": _time_text(pictures.time_utc),
        "pictures": {k: os.path.relpath(Path(p).resolve(), folder.resolve())
                     for k, p in sorted(pictures.files.items())},
        "cameras_site": (f"{STABILISED_DIR}/{SITE_FILE}" if cameras_site_file(folder) is not None else None),
        "surface": SURFACE_DIR if (folder / SURFACE_DIR).is_dir() else None,
        "change": CHANGE_DIR if (folder / CHANGE_DIR).is_dir() else None,
        "reference": None if reference is None else {
            "epoch_id": reference.epoch_id, "time_utc": _time_text(reference.pictures.time_utc),
            "folder": os.path.relpath(reference.folder.resolve(), folder.resolve())},
        **(extra or {}),
    }
    path = folder / MANIFEST
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")
    return path


def read_reference_folder(folder: Path, site: SiteConfig) -> ReferenceEpoch:
    """A reference folder (see the module text); refuses another site's, a newer format or missing parts."""
    path = folder / MANIFEST
    if not path.is_file():
        raise SlopewatchError(f"--reference-dir {folder}: no {MANIFEST} (not an epoch folder written by "
                              "`slopewatch pipeline epoch` or the server)")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(str(path), "json", str(exc)) from None
    if not isinstance(doc, dict) or doc.get("format") != EPOCH_FORMAT:
        raise FormatError(str(path), "format", f"expected {EPOCH_FORMAT!r}")
    document_version(doc, str(path), EPOCH_FORMAT_VERSION)
    if doc.get("site_id") != site.site_id:
        raise SlopewatchError(f"--reference-dir {folder}: belongs to site {doc.get('site_id')!r}, "
                              f"not {site.site_id!r}")
    if not (folder / SURFACE_DIR / "surface.json").is_file():
        raise SlopewatchError(f"--reference-dir {folder}: no {SURFACE_DIR}/surface.json (its surface failed or "
                              "was not built)")
    raw = doc.get("pictures")
    if not isinstance(raw, dict) or not raw:
        raise FormatError(str(path), "pictures", "expected {camera: path}")
    files = {}
    for key, rel in raw.items():
        pic = (folder / str(rel)).resolve()
        if not pic.is_file():
            raise SlopewatchError(f"--reference-dir {folder}: picture of camera {key!r} ({rel}) is missing")
        files[str(key)] = pic
    when = doc.get("time_utc")
    try:
        t = None if when is None else datetime.fromisoformat(str(when).replace("Z", "+00:00"))
    except ValueError:
        raise FormatError(str(path), "time_utc", f"{when!r} is not an ISO 8601 time") from None
    epoch_id = doc.get("epoch_id")
    return ReferenceEpoch(folder.resolve(), EpochPictures(files, t), cameras_site(folder, site),
                          epoch_id if isinstance(epoch_id, int) else None)
