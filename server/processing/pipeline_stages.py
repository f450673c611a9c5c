"""Adapters from the queue to the pipeline's pure stages (file I/O here, photogrammetry in server.pipeline).

'stabilise': each camera's picture against the same camera's picture of the reference epoch
(server.pipeline.stabilise, seed 002 eq. 4); the rotation, inliers and residual go to the stabilisations
table (read by the rotation-jump and inlier-collapse health rules). A rejected fit (fog, snow, night)
rejects the epoch with the pipeline's reason.
"""

from __future__ import annotations

from server.pipeline.commands._stabilise_io import camera_model_of, read_image, stable_mask_from_site
from server.pipeline.stabilise import stabilise
from server.processing.stages import EpochContext, EpochRejected, StabilisationOut, StageResult, register_stage


def stabilise_stage(ctx: EpochContext) -> StageResult:
    """Stabilise every camera of the epoch against the reference epoch (skipped before one is promoted)."""
    if ctx.reference is None:
        return StageResult(qc={"skipped": "no reference epoch promoted yet"})
    qc: dict[str, object] = {"reference_epoch": ctx.reference.epoch_id}
    outs = []
    for key, cap in sorted(ctx.captures.items()):
        ref = ctx.reference.captures.get(key)
        if ref is None:
            qc[key] = {"skipped": f"reference epoch has no {key} picture"}
            continue
        section = ctx.site.cameras[key]
        result = stabilise(read_image(ref.path, "reference picture", gray=True),
                           read_image(cap.path, "picture", gray=True), camera_model_of(section),
                           stable_mask_from_site(ctx.site, key), rng=ctx.epoch_id)
        doc = result.to_dict()
        qc[key] = {k: doc[k] for k in ("verdict", "reason", "model", "rotation_deg", "rotation_sigma_deg",
                                       "inliers", "matches", "residual_px", "coverage")}
        if result.verdict != "ok":
            raise EpochRejected(f"stabilisation of camera {key} refused: {result.reason}")
        omega, phi, kappa = result.rotation_deg
        outs.append(StabilisationOut(key, omega, phi, kappa, result.inliers, result.residual_px))
    return StageResult(qc=qc, stabilisations=outs)


register_stage("stabilise", stabilise_stage)
