"""Pipeline stages for the processing queue: stabilise, surface and change, as thin adapters.

Each adapter reads the files named in the EpochContext, calls the pipeline command that does the work on
files (so the queue and `slopewatch pipeline ...` run the very same code), and reports QC and products.
Products of one epoch live under its product folder:

    stabilised/site.toml   the site with each camera's orientation corrected by its box rotation
    surface/               `slopewatch pipeline surface` output (original pictures + stabilised/site.toml)
    change/                `slopewatch pipeline change` output

The box rotation is folded into the epoch's exterior orientation rather than into resampled pictures, so
the pictures are resampled once, by rectification (undistortion, attitude and epipolar geometry in one
remap): a second bicubic resampling blurs the sub-pixel texture the matcher needs (full-resolution twin:
median matching precision 0.24 px on resampled pictures, above the 0.2 px fog threshold).

The reference epoch itself is not stabilised (it defines the attitude) and has no change products.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import tomli_w
from numpy.typing import NDArray

from server.processing.stages import (
    EpochContext,
    EpochRejected,
    ProductOut,
    SeriesOut,
    StabilisationOut,
    StageResult,
    register_stage,
)
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_bytes
from shared.geometry.camera import CameraModel

STABILISE_MODEL: Literal["rotation"] = "rotation"
PRODUCT_KINDS = {".tif": "geotiff", ".png": "png", ".geojson": "geojson", ".csv": "csv", ".json": "json",
                 ".ply": "ply", ".las": "las", ".txt": "txt"}


def _is_reference(ctx: EpochContext) -> bool:
    return ctx.reference is None or ctx.reference.epoch_id == ctx.epoch_id


def _run_command(module: Any, argv: list[str]) -> None:
    """Run a pipeline command module exactly as the CLI would."""
    parser = argparse.ArgumentParser(prog=f"pipeline {module.NAME}")
    module.add_arguments(parser)
    code = module.run(parser.parse_args(argv))
    if code != 0:
        raise SlopewatchError(f"pipeline {module.NAME} exited with status {code}")


def _camera_model(ctx: EpochContext, key: str) -> CameraModel:
    s = ctx.site.cameras[key]
    return CameraModel(s.width_px, s.height_px, s.fx_px, s.fy_px, s.cx_px, s.cy_px, s.k1, s.k2, s.p1, s.p2, s.k3)


def _stable_mask(ctx: EpochContext, key: str, model: CameraModel) -> NDArray[np.uint8] | None:
    polygons = [np.round(np.array(p.vertices_px, np.float64)).astype(np.int32)
                for p in ctx.site.stable_areas if p.camera == key]
    if not polygons:
        return None
    mask = np.zeros((model.height_px, model.width_px), np.uint8)
    cv2.fillPoly(mask, polygons, 255)
    return mask


def _read_colour(path: Path) -> NDArray[np.uint8]:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise EpochRejected(f"picture {path.name} cannot be decoded")
    return np.asarray(image, np.uint8)


def _products(folder: Path, prefix: str) -> list[ProductOut]:
    out = []
    for path in sorted(folder.iterdir()):
        kind = PRODUCT_KINDS.get(path.suffix.lower())
        if path.is_file() and kind is not None:
            out.append(ProductOut(name=f"{prefix}/{path.name}", path=path, kind=kind))
    return out


def stabilise_stage(ctx: EpochContext) -> StageResult:
    """Rotation of each box against its reference picture (seed 002 sect. 3.1), folded into its orientation."""
    from server.pipeline.stabilise import stabilise

    if _is_reference(ctx):
        return StageResult(qc={"skipped": "reference epoch: it defines the attitude"})
    assert ctx.reference is not None
    out = ctx.product_dir / "stabilised"
    out.mkdir(parents=True, exist_ok=True)
    qc: dict[str, Any] = {"model": STABILISE_MODEL, "reference_epoch_id": ctx.reference.epoch_id}
    stabilisations = []
    site_doc = ctx.site.model_dump(mode="json", exclude_none=True)
    for key, cap in sorted(ctx.captures.items()):
        ref_cap = ctx.reference.captures.get(key)
        if ref_cap is None:
            raise EpochRejected(f"the reference epoch has no picture of camera {key!r}")
        model = _camera_model(ctx, key)
        image, reference = _read_colour(cap.path), _read_colour(ref_cap.path)
        result = stabilise(reference, image, model, _stable_mask(ctx, key, model), STABILISE_MODEL,
                           rng=ctx.epoch_id)
        qc[key] = {k: v for k, v in result.to_dict().items() if k not in {"homography", "rotation"}}
        if result.verdict != "ok":
            raise EpochRejected(f"camera {key!r} not stabilised: {result.reason}")
        orientation = site_doc["cameras"][key].get("orientation")
        if orientation is not None:
            site_doc["cameras"][key]["orientation"] = corrected_orientation(orientation, result.rotation)
        omega, phi, kappa = result.rotation_deg
        stabilisations.append(StabilisationOut(key, omega, phi, kappa, result.inliers, result.residual_px))
    atomic_write_bytes(out / "site.toml", tomli_w.dumps(site_doc).encode())
    return StageResult(qc=qc, stabilisations=stabilisations, products=_products(out, "stabilised"))


def corrected_orientation(orientation: dict[str, Any], rotation: NDArray[np.float64]) -> dict[str, Any]:
    """The site.toml orientation of a camera whose box turned by `rotation` since the reference picture.

    The stabilisation H = K R K^-1 takes image pixels to reference pixels, so camera directions map as
    d_ref = R d_img; with camera-to-world rotations, R_cw(epoch) = R_cw(reference) R (seed 002 eq. 4).
    """
    from shared.geometry.rotation import opk_deg_to_r_cw, r_cw_to_opk_deg

    r_ref = opk_deg_to_r_cw(orientation["omega_deg"], orientation["phi_deg"], orientation["kappa_deg"])
    omega, phi, kappa = r_cw_to_opk_deg(r_ref @ np.asarray(rotation, np.float64))
    return {**orientation, "omega_deg": omega, "phi_deg": phi, "kappa_deg": kappa}


def surface_stage(ctx: EpochContext) -> StageResult:
    """Surface model of the epoch from its (stabilised) pair: `slopewatch pipeline surface`."""
    from server.commands.pipeline import surface

    if set(ctx.captures) < {"left", "right"}:
        raise EpochRejected("a surface needs both the left and the right picture")
    site_file = _epoch_site(ctx)
    left, right = ctx.captures["left"].path, ctx.captures["right"].path
    out = ctx.product_dir / "surface"
    argv = ["--site", str(site_file), "--left", str(left), "--right", str(right), "--out", str(out),
            "--grid-step-px", str(ctx.config.processing.point_spacing_px)]
    if not _is_reference(ctx):
        assert ctx.reference is not None
        argv += ["--reference", str(ctx.reference.product_dir / "surface")]
    _run_command(surface, argv)
    report = json.loads((out / "report.json").read_text())
    qc = {"points": report["points"], "coverage": report["coverage"], "timings_s": report["timings_s"]}
    return StageResult(qc=qc, products=_products(out, "surface"))


def change_stage(ctx: EpochContext) -> StageResult:
    """Displacement against the reference surface: `slopewatch pipeline change` (seed 000 sect. 3)."""
    from server.commands.pipeline import change

    if _is_reference(ctx):
        return StageResult(qc={"skipped": "reference epoch: nothing to compare with"})
    assert ctx.reference is not None
    out = ctx.product_dir / "change"
    _run_command(change, ["--site", str(ctx.config.site_file), "--reference",
                          str(ctx.reference.product_dir / "surface"), "--epoch", str(ctx.product_dir / "surface"),
                          "--epoch-site", str(_epoch_site(ctx)), "--out", str(out)])
    report = json.loads((out / "report.json").read_text())
    zones = {vp.id: vp.zone for vp in ctx.site.virtual_points}
    series = []
    for row in report.get("virtual_points", []):
        magnitude = row.get("magnitude_m")
        if magnitude is None or not math.isfinite(float(magnitude)):
            continue
        series.append(SeriesOut(row["point"], float(magnitude), zones.get(row["point"]),
                                _finite_or_none(row.get("dx_m")), _finite_or_none(row.get("dy_m")),
                                _finite_or_none(row.get("dz_m"))))
    qc = {k: report[k] for k in ("stable_before", "stable_after", "change_mask") if k in report}
    products = [p for p in _products(out, "change") if p.name != "change/report.json"]
    # the API's "latest displacement" links take the first product of each kind: displacement first
    products.sort(key=lambda p: (not p.name.startswith("change/displacement"), p.name))
    return StageResult(qc=qc, series=series, products=products)


def _epoch_site(ctx: EpochContext) -> Path:
    """The site.toml that holds this epoch's camera orientations (stabilised unless it is the reference)."""
    return Path(ctx.config.site_file) if _is_reference(ctx) else ctx.product_dir / "stabilised" / "site.toml"


def _finite_or_none(value: Any) -> float | None:
    return float(value) if value is not None and math.isfinite(float(value)) else None


register_stage("stabilise", stabilise_stage)
register_stage("surface", surface_stage)
register_stage("change", change_stage)
