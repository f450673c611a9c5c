"""stabilise_epoch: each box's rotation since the reference picture, folded into the epoch's orientations.

The box rotation is folded into the epoch's exterior orientation (stabilised/site.toml) rather than into
resampled pictures, so the pictures are resampled once, by rectification (undistortion, attitude and epipolar
geometry in one remap): a second bicubic resampling blurs the sub-pixel texture the matcher needs
(full-resolution twin: median matching precision 0.24 px on resampled pictures, above the 0.2 px fog limit).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomli_w
from numpy.typing import NDArray

from server.epoch.files import camera_model_of, read_picture, stable_mask_from_site
from server.epoch.folder import SITE_FILE, EpochPictures, ReferenceEpoch
from server.epoch.refusals import EpochRefused
from server.epoch.results import CameraRotation, StabiliseResult, products_in
from server.epoch.surface_folder import discard, publish, staging_dir
from server.pipeline.reference_features import ReferenceFeatures
from server.pipeline.stabilise import stabilise
from server.pipeline.stabilise_features import to_gray
from shared.config.loader import parse_config
from shared.config.site import SiteConfig
from shared.fsutil import atomic_write_bytes, sha256_file
from shared.geometry.rotation import opk_deg_to_r_cw, r_cw_to_opk_deg

MODEL: Literal["rotation"] = "rotation"
REFERENCE_FEATURES_DIR = "stabilise_reference"  # beside the reference's products, rebuilt when they do not fit
# the stabilisation's reasons (server/pipeline/stabilise.py) and the cause each one names
REASON_CAUSES = (("too few inliers", "too_few_inliers"), ("poor coverage", "poor_coverage"),
                 ("residual too high", "residual"))


def corrected_orientation(orientation: dict[str, Any], rotation: NDArray[np.float64]) -> dict[str, Any]:
    """The site.toml orientation of a camera whose box turned by `rotation` since the reference picture.

    The stabilisation H = K R K^-1 takes image pixels to reference pixels, so camera directions map as
    d_ref = R d_img; with camera-to-world rotations, R_cw(epoch) = R_cw(reference) R (seed 002 eq. 4).
    """
    r_ref = opk_deg_to_r_cw(orientation["omega_deg"], orientation["phi_deg"], orientation["kappa_deg"])
    omega, phi, kappa = r_cw_to_opk_deg(r_ref @ np.asarray(rotation, np.float64))
    return {**orientation, "omega_deg": omega, "phi_deg": phi, "kappa_deg": kappa}


def reference_features_file(reference: ReferenceEpoch, camera: str) -> Path:
    """Where the reference picture's stabilisation features of one camera are kept: in the reference's folder."""
    return reference.folder / REFERENCE_FEATURES_DIR / f"{camera}.npz"


def _reference_gray(features: ReferenceFeatures, path: Path) -> NDArray[np.uint8]:
    """The reference picture's grey levels, kept with its features (decoding its JPEG costs 0.4 s at 21 MP)."""
    got = features.get("gray", {}, lambda: {"gray": to_gray(read_picture(path, "reference picture"))})
    return np.asarray(got["gray"], np.uint8)


def _cause(reason: str) -> str:
    return next((cause for prefix, cause in REASON_CAUSES if reason.startswith(prefix)), "not_stabilised")


def _stabilise_camera(site: SiteConfig, key: str, path: Path, reference: ReferenceEpoch, seed: int,
                      ) -> tuple[CameraRotation, dict[str, Any] | None, float]:
    """One camera's rotation against its reference picture, its corrected orientation (None: the reference
    site has none) and the seconds it took; refuses the epoch naming the camera and the reason."""
    t0 = time.perf_counter()
    if key not in site.cameras:
        raise EpochRefused(f"picture of camera {key!r}, which site {site.site_id!r} does not have", "input")
    ref_path = reference.pictures.files.get(key)
    if ref_path is None:
        raise EpochRefused(f"the reference epoch has no picture of camera {key!r}", "no_reference")
    model = camera_model_of(site.cameras[key])
    image = read_picture(path, f"picture of camera {key!r}")
    if not ref_path.is_file():
        read_picture(ref_path, "reference picture")  # the error it gives for a missing file
    with ReferenceFeatures(reference_features_file(reference, key), sha256_file(ref_path)) as features:
        result = stabilise(_reference_gray(features, ref_path), image, model, stable_mask_from_site(site, key),
                           MODEL, rng=seed, reference_features=features)
    qc = {k: v for k, v in result.to_dict().items() if k not in {"homography", "rotation"}}
    qc["reference_features"] = "computed" if features.misses else "read"  # from the reference's folder
    if result.verdict != "ok":
        which = "" if reference.epoch_id is None else f" epoch {reference.epoch_id}"
        raise EpochRefused(f"camera {key!r} not stabilised against the reference{which}: {result.reason}",
                           _cause(result.reason))
    ref_orientation = reference.site.cameras[key].orientation if key in reference.site.cameras else None
    orientation = None
    if ref_orientation is not None:
        orientation = corrected_orientation(ref_orientation.model_dump(), result.rotation)
    omega, phi, kappa = result.rotation_deg
    return CameraRotation(key, float(omega), float(phi), float(kappa), int(result.inliers),
                          float(result.residual_px), qc), orientation, time.perf_counter() - t0


def stabilise_epoch(site: SiteConfig, pictures: EpochPictures, reference: ReferenceEpoch, out: Path, *,
                    seed: int = 0, replace_out: bool = False) -> StabiliseResult:
    """Rotation of every camera's box against the reference picture (seed 002 sect. 3.1, 3-DoF H = K R K^-1).

    Each camera's corrected orientation chains the reference's own orientation (the site's, or its
    stabilised one) with the rotation found. Writes out/site.toml; a camera that cannot be stabilised
    (fog, snow, night, a changed view) refuses the epoch, naming the camera and the reason.
    """
    t0 = time.perf_counter()
    doc = site.model_dump(mode="json", exclude_none=True)
    cameras: dict[str, CameraRotation] = {}
    timings: dict[str, float] = {}
    # one camera after the other on the calling thread: two threads took the full-res twin's cameras from
    # 2.43-2.77 to 1.92-1.98 s, but their working sets at once (1217 against 744 MB) stay with the process
    # and raised the epoch's peak from 2.81 to 3.14 GB, above #25's 3 GB (epoch_chain_x1_stabilise_threads.md);
    # even one pool thread added 174 MB (its freed memory stays in its own arena)
    for key, path in sorted(pictures.files.items()):
        cameras[key], orientation, timings[f"camera_{key}_s"] = _stabilise_camera(site, key, path, reference, seed)
        if orientation is not None:
            doc["cameras"][key]["orientation"] = orientation
    corrected = parse_config(doc, SiteConfig, "stabilised site")
    stage = staging_dir(out, replace=replace_out)
    try:
        atomic_write_bytes(stage / SITE_FILE, tomli_w.dumps(doc).encode())
        publish(stage, out)
    except BaseException:
        discard(stage)
        raise
    return StabiliseResult(cameras=cameras, site=corrected, site_file=out / SITE_FILE,
                           reference_epoch_id=reference.epoch_id, products=products_in(out, out.name),
                           timings_s={**{k: round(v, 3) for k, v in timings.items()},
                                      "total_s": round(time.perf_counter() - t0, 3)})
