"""The archive benchmark's stage: a fixed amount of single-threaded CPU work per epoch, then one product."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from server.processing.stages import EpochContext, ProductOut, SeriesOut, StageResult
from shared.fsutil import atomic_write_text

WORK_FILE = "bench_work_ffts.txt"  # in the data dir: how many 256x256 FFTs an epoch costs (0: none)


def crunch(ctx: EpochContext) -> StageResult:
    """Hash the pictures, run N 2-D FFTs seeded by them (N from DATA/bench_work_ffts.txt), write a result."""
    digest = hashlib.sha256()
    for key in sorted(ctx.captures):
        digest.update(ctx.captures[key].path.read_bytes())
    work = Path(ctx.config.data_dir) / WORK_FILE
    ffts = int(work.read_text()) if work.exists() else 0
    rng = np.random.default_rng(int.from_bytes(digest.digest()[:8], "big"))
    field = rng.standard_normal((256, 256))
    total = 0.0
    for _ in range(ffts):
        field = np.real(np.fft.ifft2(np.fft.fft2(field) * 0.999))
        total += float(field[0, 0])
    path = ctx.product_dir / "crunch.json"
    atomic_write_text(path, json.dumps({"format_version": 1, "pictures_sha256": digest.hexdigest(),
                                        "ffts": ffts, "checksum": round(total, 9)}))
    return StageResult(qc={"ffts": ffts}, products=[ProductOut("crunch.json", path, "json")],
                       series=[SeriesOut("p1", 0.001 * ctx.epoch_id, zone="lobe")])
