"""The twin's public API: render a whole twin folder, or one picture on demand, and read the truth back.

    render_scene(config, out_dir)                  -> RenderSummary   (what `slopewatch twin render` does)
    render_capture(source, camera_key, epoch|time) -> Capture         (the station's simulated camera)
    load_twin_config(twin_dir)                     -> TwinConfig
    load_truth(twin_dir, epoch)                    -> (arrays, document)

The folder layout is documented in shared/twin/README.md.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from numpy.typing import NDArray

from shared.errors import FormatError, SlopewatchError
from shared.fsutil import atomic_write_bytes, atomic_write_text, fsync_dir
from shared.twin.config import TWIN_FORMAT_VERSION, TwinConfig
from shared.twin.imaging import RenderOptions, prepare_epoch
from shared.twin.products import (
    TRUTH_FORMAT_VERSION,
    Capture,
    make_capture,
    site_config,
    truth_arrays,
    truth_document,
)
from shared.twin.scene import CAMERA_KEYS, Scene, scene_for
from shared.versions import document_version
from shared.wire import dump_sidecar, sidecar_name

TWIN_FILE = "twin.json"


@dataclass(frozen=True)
class RenderSummary:
    """What render_scene wrote."""

    out_dir: Path
    epochs: int
    images: int
    seconds: float
    site_toml: Path

    def as_json(self) -> dict[str, Any]:
        """JSON-friendly view."""
        return {"out_dir": str(self.out_dir), "epochs": self.epochs, "images": self.images,
                "seconds": round(self.seconds, 3), "site_toml": str(self.site_toml)}


def site_toml_text(scene: Scene) -> str:
    """The site.toml text of a scene (validated by shared.config.site.SiteConfig)."""
    site = site_config(scene)
    data = site.model_dump(mode="json", exclude_none=True)
    header = ("# slopewatch site.toml written by the digital twin: calibration at the render scale,\n"
              "# true reference orientations, areas (pixels) and virtual/control points (world metres).\n")
    return header + tomli_w.dumps(data)


def _write_npz(path: Path, arrays: dict[str, NDArray[Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as handle:
        np.savez_compressed(handle, **arrays)  # type: ignore[arg-type]
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def render_pair(scene: Scene, index: int, workers: int = 1) -> dict[str, Capture]:
    """Render both cameras of one epoch, in parallel threads when workers > 1 (same bytes either way)."""
    if workers <= 1:
        return {key: make_capture(scene, key, index) for key in CAMERA_KEYS}
    prepare_epoch(scene, index)
    with ThreadPoolExecutor(max_workers=min(workers, len(CAMERA_KEYS))) as pool:
        futures = {key: pool.submit(make_capture, scene, key, index) for key in CAMERA_KEYS}
        return {key: f.result() for key, f in futures.items()}


def write_epoch(scene: Scene, out_dir: Path, index: int, workers: int = 1) -> dict[str, Capture]:
    """Render and write one epoch (both cameras, sidecars and truth) into a twin folder."""
    edir = out_dir / "epochs" / f"{index:03d}"
    edir.mkdir(parents=True, exist_ok=True)
    captures: dict[str, Capture] = {}
    for key, cap in render_pair(scene, index, workers).items():
        atomic_write_bytes(edir / cap.file_name, cap.jpeg)
        atomic_write_text(edir / sidecar_name(cap.file_name), dump_sidecar(cap.sidecar))
        captures[key] = cap
    tdir = out_dir / "truth"
    tdir.mkdir(exist_ok=True)
    _write_npz(tdir / f"{index:03d}.npz", truth_arrays(scene, index))
    doc = truth_document(scene, index, captures)
    atomic_write_text(tdir / f"{index:03d}.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return captures


def render_scene(config: TwinConfig, out_dir: str | Path,
                 progress: Callable[[int, float], None] | None = None, workers: int = 1) -> RenderSummary:
    """Render every epoch of a config into out_dir (built in a temp folder, renamed when complete)."""
    final = Path(out_dir)
    if final.exists() and (not final.is_dir() or any(final.iterdir())):
        raise SlopewatchError(f"{final}: exists and is not an empty folder; choose a new --out")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    start = time.perf_counter()
    try:
        scene = scene_for(config)
        atomic_write_text(tmp / TWIN_FILE, config.model_dump_json(indent=2) + "\n")
        atomic_write_text(tmp / "site.toml", site_toml_text(scene))
        for index in range(config.epochs):
            t0 = time.perf_counter()
            write_epoch(scene, tmp, index, workers)
            if progress is not None:
                progress(index, time.perf_counter() - t0)
        if final.exists():
            final.rmdir()
        os.replace(tmp, final)
        fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return RenderSummary(final, config.epochs, 2 * config.epochs, time.perf_counter() - start, final / "site.toml")


def load_twin_config(twin_dir: str | Path) -> TwinConfig:
    """Read DIR/twin.json (refused when written by a newer version)."""
    path = Path(twin_dir) / TWIN_FILE
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError) as exc:
        raise FormatError(str(path), "<document>", f"cannot read the twin config: {exc}") from None
    document_version(data, str(path), TWIN_FORMAT_VERSION)
    return TwinConfig.model_validate(data)


def render_capture(source: TwinConfig | str | Path, camera_key: str, when: int | datetime,
                   options: RenderOptions | None = None) -> Capture:
    """Render one camera's picture on demand: `when` is an epoch index or a UTC time.

    For a time, the scene state of the nearest scheduled epoch is used and the sidecar carries the given
    time. The scene is built once per process and config (cached).
    """
    cfg = source if isinstance(source, TwinConfig) else load_twin_config(source)
    if camera_key not in CAMERA_KEYS:
        raise SlopewatchError(f"unknown camera '{camera_key}': expected one of {', '.join(CAMERA_KEYS)}")
    scene = scene_for(cfg)
    if isinstance(when, datetime):
        if when.tzinfo is None:
            raise SlopewatchError("render_capture needs an aware UTC time")
        return make_capture(scene, camera_key, scene.epoch_at(when), when=when, options=options)
    if when < 0:
        raise SlopewatchError(f"epoch {when} is negative")
    return make_capture(scene, camera_key, when, options=options)


def load_truth(twin_dir: str | Path, epoch: int,
               names: Sequence[str] | None = None) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Read truth/NNN.npz (all arrays, or only `names`) and truth/NNN.json (refused when newer)."""
    base = Path(twin_dir) / "truth" / f"{epoch:03d}"
    doc = json.loads(base.with_suffix(".json").read_text("utf-8"))
    document_version(doc, str(base.with_suffix(".json")), TRUTH_FORMAT_VERSION)
    with np.load(base.with_suffix(".npz")) as npz:
        arrays = {k: npz[k] for k in (npz.files if names is None else names)}
    return arrays, doc
