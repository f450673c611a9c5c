"""site.toml updates for the calibration commands (validated before anything is written) and CSV readers."""

from __future__ import annotations

import csv
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from numpy.typing import NDArray

from shared.config.loader import parse_config
from shared.config.site import SITE_FORMAT_VERSION, SiteConfig
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_bytes
from shared.geometry.camera import Pose, orientation_from_pose
from shared.versions import document_version


def update_site_camera(path: str | Path, camera: str, values: dict[str, Any],
                       new_section: dict[str, Any] | None = None) -> SiteConfig:
    """Set keys of [cameras.NAME] (creating it from new_section when absent), validate, write atomically.

    The whole file is re-validated with the new values before the temp file is renamed over it, so a bad
    calibration never reaches disk. Comments in the file are not preserved (TOML writers drop them).
    """
    return update_site_cameras(path, {camera: values}, new_section)


def update_site_cameras(path: str | Path, values: dict[str, dict[str, Any]],
                        new_section: dict[str, Any] | None = None) -> SiteConfig:
    """update_site_camera for several cameras at once: one validation, one atomic write (all or nothing)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SlopewatchError(f"{p}: no such site file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SlopewatchError(f"{p}: not valid TOML: {exc}") from None
    document_version(data, str(p), SITE_FORMAT_VERSION, default=1)
    cams = data.setdefault("cameras", {})
    for camera, vals in values.items():
        if camera not in cams:
            if new_section is None:
                raise SlopewatchError(f"{p}: camera '{camera}' is not one of {sorted(cams)}; give --station-id "
                                      "to create it")
            cams[camera] = dict(new_section)
        cams[camera].update(vals)
    site = parse_config(data, SiteConfig, str(p))
    atomic_write_bytes(p, tomli_w.dumps(data).encode("utf-8"))
    return site


def write_orientations(path: str | Path, poses: dict[str, Pose]) -> str:
    """Write each camera's exterior orientation into site.toml (validated, one atomic write); the path written."""
    for camera, pose in poses.items():
        if not (np.isfinite(pose.centre_m).all() and np.isfinite(pose.r_cw).all()):
            raise SlopewatchError(f"the orientation of camera '{camera}' is not finite: nothing written")
    update_site_cameras(path, {c: {"orientation": orientation_from_pose(pose).model_dump()}
                               for c, pose in poses.items()})
    return str(path)


def read_points_csv(path: str | Path, columns: tuple[str, ...]) -> dict[str, NDArray[np.float64]]:
    """A CSV with a 'label' column and numeric columns -> {label: values}; clear errors on bad rows."""
    p = Path(path)
    if not p.is_file():
        raise SlopewatchError(f"{p}: no such file")
    out: dict[str, NDArray[np.float64]] = {}
    with p.open(newline="", encoding="utf-8-sig") as handle:  # -sig: spreadsheet exports start with a BOM
        reader = csv.DictReader(handle)
        header = [h.strip() for h in (reader.fieldnames or [])]
        lower = {h.lower(): h for h in header}
        missing = [c for c in ("label", *columns) if c.lower() not in lower]
        if missing:
            raise SlopewatchError(f"{p}: missing column(s) {missing}; expected label,{','.join(columns)}")
        for line, row in enumerate(reader, start=2):
            row = {k.strip(): v for k, v in row.items() if k is not None}
            try:
                vals = np.array([float(row[lower[c.lower()]]) for c in columns])
            except (TypeError, ValueError):
                raise SlopewatchError(f"{p}: line {line}: expected numbers in {list(columns)}") from None
            if not np.all(np.isfinite(vals)):
                raise SlopewatchError(f"{p}: line {line}: non-finite value")
            label = (row[lower["label"]] or "").strip()
            if not label:
                raise SlopewatchError(f"{p}: line {line}: no label")
            if label in out:
                raise SlopewatchError(f"{p}: line {line}: label '{label}' appears twice")
            out[label] = vals
    if not out:
        raise SlopewatchError(f"{p}: no points")
    return out
