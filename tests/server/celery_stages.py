"""A cheap deterministic stage for the executor tests: a product and series values from the pictures' bytes."""

from __future__ import annotations

import hashlib
import json
import os
import time

from server.processing.stages import EpochContext, ProductOut, SeriesOut, StageResult
from shared.fsutil import atomic_write_text
from tests.server.factory import T0


def marked(ctx: EpochContext) -> StageResult:
    """Hash the pictures, wait $SW_STAGE_SLEEP s (a stage in progress), write one product and two values."""
    digest = hashlib.sha256()
    for key in sorted(ctx.captures):
        digest.update(ctx.captures[key].path.read_bytes())
    time.sleep(float(os.environ.get("SW_STAGE_SLEEP", "0")))
    hours = (ctx.t_utc - T0).total_seconds() / 3600.0
    moved_m = round(0.002 * hours, 6)
    folder = ctx.product_dir / "marked"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "result.json"
    atomic_write_text(path, json.dumps({"format_version": 1, "pictures_sha256": digest.hexdigest(),
                                        "moved_m": moved_m}))
    return StageResult(qc={"moved_m": moved_m}, products=[ProductOut("result.json", path, "json")],
                       series=[SeriesOut("p1", moved_m, zone="lobe"), SeriesOut("p2", moved_m / 2, zone="lobe")])
