"""process_epoch: one epoch end to end against a reference folder, as the server's queue runs it stage by stage.

Without a reference the epoch is built as one (its surface only: it defines the slope frame, the grid and
the attitude); with one it is stabilised against the reference's pictures, its surface is gridded on the
reference's and compared with it. Either way the folder written can serve as a later epoch's reference.
"""

from __future__ import annotations

import shutil
from datetime import datetime
from pathlib import Path

from server.epoch.change import REFERENCE_CACHE_DIR, ChangeOptions, SurfaceSide, compare_with_reference
from server.epoch.files import read_sidecar
from server.epoch.folder import (
    CHANGE_DIR,
    PICTURES_DIR,
    STABILISED_DIR,
    SURFACE_DIR,
    EpochPictures,
    ReferenceEpoch,
    write_manifest,
)
from server.epoch.results import EpochResult
from server.epoch.stabilise import stabilise_epoch
from server.epoch.surface import SurfaceOptions, build_surface
from server.epoch.surface_folder import check_out
from shared.config.site import SiteConfig
from shared.fsutil import atomic_write_bytes, fsync_dir
from shared.wire import sidecar_name


def capture_time(left: Path) -> tuple[datetime | None, str]:
    """The capture time in the left picture's sidecar (IMG.jpg.json), if it has one, and where it came from."""
    side = read_sidecar(left)
    if side is None:
        return None, "unknown (products dated by their creation time)"
    return side.captured_at_utc, f"sidecar {sidecar_name(left.name)}"


def _copy_pictures(pictures: EpochPictures, folder: Path) -> EpochPictures:
    """Copies of the pictures (and their sidecars) in folder, so the epoch folder stands on its own."""
    folder.mkdir()
    files = {}
    for key, src in sorted(pictures.files.items()):
        dst = folder / f"{key}{src.suffix.lower() or '.jpg'}"
        atomic_write_bytes(dst, src.read_bytes())
        side = src.with_name(sidecar_name(src.name))
        if side.is_file():
            atomic_write_bytes(dst.with_name(sidecar_name(dst.name)), side.read_bytes())
        files[key] = dst
    fsync_dir(folder)
    return EpochPictures(files, pictures.time_utc)


def process_epoch(site: SiteConfig, pictures: EpochPictures, out: Path, reference: ReferenceEpoch | None, *,
                  surface_options: SurfaceOptions | None = None, change_options: ChangeOptions | None = None,
                  seed: int = 0, time_source: str = "given") -> EpochResult:
    """Stabilise, build the surface and compare with the reference; out must not exist or be empty.

    Sub-folders are each written staged and renamed; epoch.json comes last, so a folder without it is
    incomplete. On any failure (a refusal too) everything written under out is removed again.
    """
    so = surface_options or SurfaceOptions()
    check_out(out)
    left, right = pictures.pair(so.left_camera, so.right_camera)
    created = not out.exists()
    out.mkdir(exist_ok=True)
    try:
        pics = _copy_pictures(EpochPictures({so.left_camera: left, so.right_camera: right}, pictures.time_utc),
                              out / PICTURES_DIR)
        left, right = pics.pair(so.left_camera, so.right_camera)
        stab = change = None
        if reference is None:
            surface = build_surface(site, left, right, out / SURFACE_DIR, so)
        else:
            stab = stabilise_epoch(site, pics, reference, out / STABILISED_DIR, seed=seed)
            surface = build_surface(stab.site, left, right, out / SURFACE_DIR, so,
                                    reference_surface=reference.surface_dir)
            when = None if pics.time_utc is None else pics.time_utc.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
            change = compare_with_reference(site, SurfaceSide(reference.surface_dir, reference.pictures,
                                                              reference.site),
                                            SurfaceSide(surface.folder, pics, stab.site), out / CHANGE_DIR,
                                            change_options, epoch_time_utc=when, time_source=time_source,
                                            cache_dir=reference.folder / REFERENCE_CACHE_DIR)
        timings = {"surface": surface.timings_s}
        if stab is not None and change is not None:
            timings = {"stabilise": stab.timings_s, **timings, "change": change.timings_s}
        write_manifest(out, site.site_id, pics, reference=reference, extra={"timings_s": timings})
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for child in list(out.iterdir()):
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        raise
    return EpochResult(out, pics.time_utc, stab, surface, change)
