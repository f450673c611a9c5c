"""Reading the Middlebury pairs of ../shared/data (see each folder's SOURCE.txt): what several benches share."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from bench_common import SHARED_DATA

MOTORCYCLE = SHARED_DATA / "middlebury2014-motorcycle-q"


def imread(path: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """cv2.imread that names a missing or unreadable file instead of returning None."""
    img = cv2.imread(str(path), flags)
    if img is None:
        raise FileNotFoundError(f"{path}: missing or not an image OpenCV reads")
    return np.asarray(img)


def load_motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 2014 Motorcycle pair at quarter size: left, right and the left ground truth (NaN unknown: its +inf)."""
    gt = np.load(MOTORCYCLE / "motorcycle_disp.npz")["arr_0"].astype(np.float32)
    gt[~np.isfinite(gt)] = np.nan
    return imread(MOTORCYCLE / "motorcycle_left.png"), imread(MOTORCYCLE / "motorcycle_right.png"), gt
