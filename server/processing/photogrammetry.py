"""The queue's photogrammetric stages: stabilise, surface and change, each one call of the epoch service.

The stages turn the EpochContext into the service's typed inputs (server/epoch/: EpochPictures,
ReferenceEpoch, SurfaceSide) and its typed results into QC, products and series values; the pictures stay
in the archive. Products of one epoch live under its product folder (server/epoch/folder.py):

    stabilised/site.toml   the site with each camera's orientation corrected by its box rotation
    surface/               the surface folder (build_surface)
    change/                the comparison with the reference (compare_with_reference)

The reference epoch itself is not stabilised (it defines the attitude) and has no change products.
"""

from __future__ import annotations

from typing import Any

from server.epoch.change import REFERENCE_CACHE_DIR, SurfaceSide, compare_with_reference
from server.epoch.folder import (
    CHANGE_DIR,
    STABILISED_DIR,
    SURFACE_DIR,
    EpochPictures,
    ReferenceEpoch,
    cameras_site,
    cameras_site_file,
    write_manifest,
)
from server.epoch.refusals import EpochRefused, classify
from server.epoch.results import ProductFile
from server.epoch.stabilise import corrected_orientation, stabilise_epoch
from server.epoch.surface import SurfaceOptions, build_surface
from server.processing.stage_types import EpochContext, ProductOut, SeriesOut, StageResult
from shared.config.site import SiteConfig

# surface refusals that a box rotation left uncorrected produces as well as fog does
UNSTABILISED_LOOKALIKES = frozenset({"low_contrast", "too_few_matches", "low_texture", "no_overlap"})

__all__ = ["change_stage", "corrected_orientation", "stabilise_stage", "surface_stage"]


def is_reference(ctx: EpochContext) -> bool:
    """True when the epoch is compared with nothing: there is no reference yet, or it is the reference."""
    return ctx.reference is None or ctx.reference.epoch_id == ctx.epoch_id


def pictures_of(ctx: EpochContext) -> EpochPictures:
    """The epoch's archived pictures by camera key, with the epoch time."""
    return EpochPictures({k: c.path for k, c in ctx.captures.items()}, ctx.t_utc)


def reference_of(ctx: EpochContext) -> ReferenceEpoch:
    """The reference epoch as the service takes it: its archived pictures, cameras and product folder."""
    if ctx.reference is None:
        raise EpochRefused("no reference epoch to compare with", "no_reference")
    ref = ctx.reference
    pictures = EpochPictures({k: c.path for k, c in ref.captures.items()},
                             min((c.captured_at_utc for c in ref.captures.values()), default=None))
    return ReferenceEpoch(ref.product_dir, pictures, cameras_site(ref.product_dir, ctx.site), ref.epoch_id)


def epoch_site(ctx: EpochContext) -> SiteConfig:
    """The site with this epoch's camera orientations (stabilised unless it is compared with nothing)."""
    return ctx.site if is_reference(ctx) else cameras_site(ctx.product_dir, ctx.site)


def _products(files: list[ProductFile]) -> list[ProductOut]:
    return [ProductOut(name=p.name, path=p.path, kind=p.kind) for p in files]


def _manifest(ctx: EpochContext, timings_s: dict[str, Any] | None = None) -> None:
    """epoch.json of the product folder, so that it serves as a reference folder (`pipeline epoch`) too.

    It carries each stage's timings so far (the earlier stages' from their QC, this one's as given).
    """
    ref = None if is_reference(ctx) else reference_of(ctx)
    stages = {name: qc["timings_s"] for name, qc in ctx.results.items()
              if isinstance(qc, dict) and isinstance(qc.get("timings_s"), dict)}
    stages.update(timings_s or {})
    write_manifest(ctx.product_dir, ctx.site.site_id, pictures_of(ctx), epoch_id=ctx.epoch_id, reference=ref,
                   extra={"timings_s": stages} if stages else None)


def stabilise_stage(ctx: EpochContext) -> StageResult:
    """Rotation of each box against its reference picture (seed 002 sect. 3.1), folded into its orientation."""
    if is_reference(ctx):
        return StageResult(qc={"skipped": "reference epoch: it defines the attitude"})
    ctx.product_dir.mkdir(parents=True, exist_ok=True)
    result = stabilise_epoch(ctx.site, pictures_of(ctx), reference_of(ctx), ctx.product_dir / STABILISED_DIR,
                             seed=ctx.epoch_id, replace_out=True)
    return StageResult(qc=result.qc(), stabilisations=list(result.cameras.values()),
                       products=_products(result.products))


def surface_options(ctx: EpochContext) -> SurfaceOptions:
    """The surface options of the server: its cameras, point spacing and point cloud formats."""
    return SurfaceOptions(left_camera=ctx.config.pairing.left_camera, right_camera=ctx.config.pairing.right_camera,
                          grid_step_px=ctx.config.processing.point_spacing_px,
                          cloud_formats=tuple(dict.fromkeys(ctx.config.processing.point_cloud_formats)))


def surface_stage(ctx: EpochContext) -> StageResult:
    """Surface model of the epoch from its (stabilised) pair, gridded on the reference's when there is one."""
    options = surface_options(ctx)
    left, right = pictures_of(ctx).pair(options.left_camera, options.right_camera)
    ctx.product_dir.mkdir(parents=True, exist_ok=True)
    ref_surface = None if is_reference(ctx) else reference_of(ctx).surface_dir
    try:
        result = build_surface(epoch_site(ctx), left, right, ctx.product_dir / SURFACE_DIR, options,
                               reference_surface=ref_surface, replace_out=True)
    except Exception as exc:
        outcome = classify(exc)
        if ref_surface is None or cameras_site_file(ctx.product_dir) is not None or outcome.verdict != "rejected" \
                or outcome.cause not in UNSTABILISED_LOOKALIKES:
            raise
        # matching against the reference's band with the installation's attitude: a turned box looks like fog
        raise EpochRefused(f"{outcome.reason}; but the epoch was not stabilised against the reference (no "
                           "'stabilise' stage before 'surface' in processing.stages), and an uncorrected box "
                           "rotation gives the same symptom", "not_stabilised") from exc
    _manifest(ctx, {"surface": result.timings_s})
    qc = {"points": result.points, "coverage": result.coverage, "timings_s": result.timings_s}
    return StageResult(qc=qc, products=_products(result.products))


def change_stage(ctx: EpochContext) -> StageResult:
    """Displacement against the reference surface (seed 000 sect. 3), and the virtual points' series values."""
    if is_reference(ctx):
        return StageResult(qc={"skipped": "reference epoch: nothing to compare with"})
    reference = reference_of(ctx)
    pictures = pictures_of(ctx)
    when = ctx.t_utc.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    result = compare_with_reference(
        ctx.site, SurfaceSide(reference.surface_dir, reference.pictures, reference.site),
        SurfaceSide(ctx.product_dir / SURFACE_DIR, pictures, epoch_site(ctx)), ctx.product_dir / CHANGE_DIR,
        epoch_time_utc=when, time_source="epoch (database)", replace_out=True,
        cache_dir=reference.folder / REFERENCE_CACHE_DIR)
    _manifest(ctx, {"change": result.timings_s})
    series = [SeriesOut(p.point_id, p.magnitude_m, p.zone, p.dx_m, p.dy_m, p.dz_m)
              for p in result.points if p.magnitude_m is not None]
    qc: dict[str, Any] = {**result.qc, "reference_epoch_id": reference.epoch_id, "timings_s": result.timings_s}
    return StageResult(qc=qc, series=series, products=_products(result.products))

