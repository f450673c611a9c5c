"""Built-in stages: 'verify' decodes both pictures (reduced) and writes a preview of each."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from server.ingest.imagecheck import ImageRefused, decode_jpeg_strict
from server.processing.stage_types import EpochContext, EpochRejected, ProductOut, StageResult
from shared.fsutil import atomic_write_bytes

PREVIEW_REDUCTION = 8
DARK_MEAN = 8.0
FLAT_STD = 1.0


def verify(ctx: EpochContext) -> StageResult:
    """Decode every picture at 1/8 size (all entropy-coded data is read, strictly), check it, write a preview."""
    qc: dict[str, Any] = {}
    products = []
    ctx.product_dir.mkdir(parents=True, exist_ok=True)
    for key, cap in sorted(ctx.captures.items()):
        data = np.fromfile(cap.path, dtype=np.uint8)
        image: Any
        if data[:2].tobytes() == b"\xff\xd8":  # JPEG: strict, so damaged scan data is not painted grey
            try:
                image = decode_jpeg_strict(data.tobytes(), PREVIEW_REDUCTION)[:, :, 0]
            except ImageRefused as exc:
                raise EpochRejected(f"picture {cap.capture_id}: {exc}", "undecodable") from None
        else:
            image = cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_8)
        if image is None:
            raise EpochRejected(f"picture {cap.capture_id} cannot be decoded", "undecodable")
        expected = (-(-cap.height_px // PREVIEW_REDUCTION), -(-cap.width_px // PREVIEW_REDUCTION))
        if abs(image.shape[0] - expected[0]) > 1 or abs(image.shape[1] - expected[1]) > 1:
            raise EpochRejected(f"picture {cap.capture_id} decodes to {image.shape[1]}x{image.shape[0]} at 1/8, "
                                f"expected about {expected[1]}x{expected[0]}", "input")
        mean, std = float(image.mean()), float(image.std())
        qc[key] = {"capture_id": cap.capture_id, "mean_grey": round(mean, 3), "std_grey": round(std, 3),
                   "preview_px": [int(image.shape[1]), int(image.shape[0])]}
        if mean < DARK_MEAN:
            raise EpochRejected(f"picture {cap.capture_id} is dark (mean grey {mean:.1f}): night?", "dark")
        if std < FLAT_STD:
            raise EpochRejected(f"picture {cap.capture_id} is featureless (grey sd {std:.2f}): fog or snow?",
                                "low_texture")
        ok, png = cv2.imencode(".png", image)
        if not ok:
            raise RuntimeError("PNG encoding failed")
        path = ctx.product_dir / f"preview_{key}.png"
        atomic_write_bytes(path, png.tobytes())
        products.append(ProductOut(name=path.name, path=path, kind="png", stats=qc[key]))
    if ctx.complete:
        dts = [c.captured_at_utc for c in ctx.captures.values()]
        qc["pair_dt_s"] = abs((max(dts) - min(dts)).total_seconds())
    return StageResult(qc=qc, products=products)

