"""Correspondences for stabilisation: SIFT on a reduced level, then sub-pixel refinement at full resolution."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from server.pipeline.reference_features import ReferenceFeatures, array_sha256, cached

Array = NDArray[np.float64]
Gray = NDArray[np.uint8]


@dataclass(frozen=True)
class Matches:
    """Putative correspondences in full-resolution pixel coordinates (distorted, as in the files)."""

    uv_ref: Array
    uv_img: Array
    detect_scale: float
    keypoints_ref: int
    keypoints_img: int


def to_gray(image: NDArray[np.uint8]) -> Gray:
    """A single-channel 8-bit view of an image."""
    if image.ndim == 2:
        return image
    out: Gray = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    return out


def detect_scale_for(shape: tuple[int, ...], max_detect_px: int) -> float:
    """Scale of the reduced level: the longest side becomes at most max_detect_px."""
    return min(1.0, max_detect_px / max(shape[0], shape[1]))


def _reduce(image: Gray, scale: float) -> Gray:
    if scale >= 1.0:
        return image
    size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
    out: Gray = np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    return out


def _binary(mask: Gray) -> Gray:
    """255 where mask > 0, else 0 (OpenCV's threshold: one pass, 10x numpy's where and cast at 21 MP)."""
    if mask.dtype != np.uint8:
        return np.where(mask > 0, 255, 0).astype(np.uint8)
    out: Gray = np.asarray(cv2.threshold(np.ascontiguousarray(mask), 0, 255, cv2.THRESH_BINARY)[1], np.uint8)
    return out


def grow_mask(mask: Gray, radius_px: float) -> Gray:
    """The mask grown by radius_px in every direction (a Euclidean distance test, so any radius costs the same)."""
    inside = mask > 0
    if radius_px <= 0 or not inside.any():
        return _binary(mask)
    dist = cv2.distanceTransform(np.where(inside, 0, 255).astype(np.uint8), cv2.DIST_L2, 3)
    out: Gray = np.where(dist <= radius_px, 255, 0).astype(np.uint8)
    return out


def mask_box(mask: Gray | None, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    """Bounding box (x0, y0, x1, y1) of a mask's set pixels; the whole frame when there is no mask."""
    if mask is None:
        return 0, 0, shape[1], shape[0]
    ys = np.flatnonzero((mask > 0).any(axis=1))
    xs = np.flatnonzero((mask > 0).any(axis=0))
    if len(xs) == 0:
        return 0, 0, 0, 0
    return int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1


def _box_size(box: tuple[int, int, int, int], scale: float) -> tuple[int, int]:
    """(width, height) of a box resampled by scale (the box itself at scale >= 1)."""
    x0, y0, x1, y1 = box
    if scale >= 1.0:
        return x1 - x0, y1 - y0
    return max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale))


def _reduce_box(image: Gray, box: tuple[int, int, int, int], scale: float) -> tuple[Gray, float, float]:
    """The box of an image resampled by scale, and the exact x and y factors the resampling used."""
    x0, y0, x1, y1 = box
    crop = image[y0:y1, x0:x1]
    if scale >= 1.0:
        return crop, 1.0, 1.0
    w, h = _box_size(box, scale)
    out: Gray = np.asarray(cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA), dtype=np.uint8)
    return out, w / (x1 - x0), h / (y1 - y0)


def _level_mask(mask: Gray | None, box: tuple[int, int, int, int], size: tuple[int, int]) -> Gray | None:
    if mask is None:
        return None
    x0, y0, x1, y1 = box
    crop = _binary(mask[y0:y1, x0:x1])
    if crop.shape[::-1] != size:
        crop = np.asarray(cv2.resize(crop, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    return np.where(crop >= 128, 255, 0).astype(np.uint8)


def _sift(image: Gray, mask: Gray | None, max_features: int, tile_px: int) -> tuple[Array, NDArray[np.float32]]:
    """SIFT keypoints (N, 2) and descriptors (N, 128); images larger than tile_px are cut into tiles.

    OpenCV's SIFT doubles its input first, so its memory grows ~250 bytes per pixel (440 MB at 1.7 MP): tiles of
    at most 2/3 tile_px bound it at any level. Each tile searches its core plus a 24 px margin of context and
    keeps keypoints in its core only; the feature budget is shared by the tiles' part of the mask.
    """
    h, w = image.shape
    tiles = [(0, 0, w, h)]
    if h * w > tile_px:
        side = max(64, int(math.sqrt(tile_px * 2 / 3)))
        nx, ny = -(-w // side), -(-h // side)
        xs, ys = np.linspace(0, w, nx + 1).astype(int), np.linspace(0, h, ny + 1).astype(int)
        tiles = [(int(xs[i]), int(ys[j]), int(xs[i + 1]), int(ys[j + 1])) for j in range(ny) for i in range(nx)]
    sel = np.ones((h, w), bool) if mask is None else mask > 0
    total = max(1, int(sel.sum()))
    pts: list[Array] = []
    descs: list[NDArray[np.float32]] = []
    pad = 24
    for x0, y0, x1, y1 in tiles:
        share = int(sel[y0:y1, x0:x1].sum())
        if share == 0:
            continue
        ex0, ey0, ex1, ey1 = max(0, x0 - pad), max(0, y0 - pad), min(w, x1 + pad), min(h, y1 + pad)
        core = np.zeros((ey1 - ey0, ex1 - ex0), np.uint8)
        core[y0 - ey0:y1 - ey0, x0 - ex0:x1 - ex0] = 255
        if mask is not None:
            core &= np.where(sel[ey0:ey1, ex0:ex1], 255, 0).astype(np.uint8)
        n = max_features if len(tiles) == 1 else max(100, round(max_features * share / total))
        k, d = cv2.SIFT.create(nfeatures=n).detectAndCompute(image[ey0:ey1, ex0:ex1], core)
        if d is None or not k:
            continue
        pts.append(np.array([kp.pt for kp in k], float) + np.array([ex0, ey0], float))
        descs.append(np.asarray(d, np.float32))
    if not pts:
        return np.empty((0, 2)), np.empty((0, 128), np.float32)
    return np.vstack(pts), np.vstack(descs)


def sift_matches_at(ref: Gray, img: Gray, ref_mask: Gray | None, img_mask: Gray | None, scale: float,
                    max_features: int = 2500, ratio: float = 0.8, tile_px: int = 1600 * 1600,
                    cache: ReferenceFeatures | None = None) -> Matches:
    """SIFT at one detection scale, reference keypoints inside ref_mask and image keypoints inside img_mask.

    Only the bounding box of the masks is resampled and searched, so a finer scale over a small stable area
    costs what that area costs, not the whole frame; a box larger than tile_px is searched in tiles (see
    `_sift`). Then Lowe's ratio test and mutual best match over all the box's features. cache: the reference's
    features come from there when it holds them for this box, scale, mask and these settings.
    """
    box = mask_box(img_mask, ref.shape)  # the whole frame when the image has no mask
    if ref_mask is not None and img_mask is not None:
        rb = mask_box(ref_mask, ref.shape)
        box = (min(box[0], rb[0]), min(box[1], rb[1]), max(box[2], rb[2]), max(box[3], rb[3]))
    empty = np.empty((0, 2))
    if box[2] <= box[0] or box[3] <= box[1]:
        return Matches(empty, empty, scale, 0, 0)
    size = _box_size(box, scale)
    sx, sy = size[0] / (box[2] - box[0]), size[1] / (box[3] - box[1])

    def reference_sift() -> dict[str, NDArray[Any]]:
        ref_s, _, _ = _reduce_box(ref, box, scale)
        k, d = _sift(ref_s, _level_mask(ref_mask, box, size), max_features, tile_px)
        return {"points": k, "descriptors": d}

    found = cached(cache, f"sift-{scale:.6g}",
                   lambda: {"box": list(box), "scale": scale, "max_features": max_features, "tile_px": tile_px,
                            "mask_sha256": array_sha256(ref_mask)}, reference_sift)
    kr, dr = found["points"], found["descriptors"]
    img_s, _, _ = _reduce_box(img, box, scale)
    ki, di = _sift(img_s, _level_mask(img_mask, box, size), max_features, tile_px)
    if len(kr) < 2 or len(ki) < 2:
        return Matches(empty, empty, scale, len(kr), len(ki))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    fwd = matcher.knnMatch(dr, di, k=2)
    back = matcher.match(di, dr)
    back_best = {m.queryIdx: m.trainIdx for m in back}
    pairs = []
    for cand in fwd:
        if len(cand) < 2:
            continue
        m, second = cand
        if m.distance < ratio * second.distance and back_best.get(m.trainIdx) == m.queryIdx:
            pairs.append((m.queryIdx, m.trainIdx))
    if not pairs:
        return Matches(empty, empty, scale, len(kr), len(ki))
    pr = kr[[a for a, _ in pairs]]
    pi = ki[[b for _, b in pairs]]
    # level pixel centres -> full-resolution pixel coordinates of the frame
    f = np.array([sx, sy])
    off = np.array([box[0], box[1]], float)
    return Matches((pr + 0.5) / f - 0.5 + off, (pi + 0.5) / f - 0.5 + off, scale, len(kr), len(ki))


def sift_matches(ref: Gray, img: Gray, mask: Gray | None, max_detect_px: int = 1600,
                 max_features: int = 2500, ratio: float = 0.8, image_mask: Gray | None = None) -> Matches:
    """SIFT matches on the reduced level (longest side <= max_detect_px); image keypoints in image_mask, if any."""
    return sift_matches_at(ref, img, mask, image_mask, detect_scale_for(ref.shape, max_detect_px), max_features,
                           ratio)


def local_contrast(image: Gray | NDArray[np.float32], sigma_px: float = 3.0) -> Gray:
    """Gain- and offset-invariant image: (I - local mean) / local sd, mapped back to 8 bits."""
    f = image.astype(np.float32)
    mean = cv2.GaussianBlur(f, (0, 0), sigma_px)
    d = f - mean
    sd = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma_px)) + 2.0
    out: Gray = np.clip(128.0 + 40.0 * d / sd, 0, 255).astype(np.uint8)
    return out


def crop_box(points: Array, shape: tuple[int, ...], margin_px: int) -> tuple[int, int, int, int]:
    """Integer box (x0, y0, x1, y1) enclosing points plus a margin, clipped to the image."""
    if len(points) == 0:
        return 0, 0, shape[1], shape[0]
    x0 = max(0, int(np.floor(points[:, 0].min())) - margin_px)
    y0 = max(0, int(np.floor(points[:, 1].min())) - margin_px)
    x1 = min(shape[1], int(np.ceil(points[:, 0].max())) + margin_px + 1)
    y1 = min(shape[0], int(np.ceil(points[:, 1].max())) + margin_px + 1)
    return x0, y0, x1, y1


def lk_refine(ref: Gray, img: Gray, uv_ref: Array, uv_img_pred: Array, window_px: int = 21,
              max_fb_error_px: float = 0.1, normalise: bool = True) -> tuple[Array, NDArray[np.bool_]]:
    """Track reference points into the image at full resolution from predicted positions (pyramidal LK).

    Forward-backward check: a point is kept when tracking back lands within max_fb_error_px of where it
    started. With normalise, both images are first made gain/offset invariant (lighting drift, seed 002
    sect. 3.2). Only the bounding box of the points is processed, so 21 MP frames stay cheap.
    """
    n = len(uv_ref)
    if n == 0:
        return np.empty((0, 2)), np.zeros(0, bool)
    margin = 3 * window_px
    box_r = crop_box(uv_ref, ref.shape, margin)
    box_i = crop_box(uv_img_pred, img.shape, margin)
    x0, y0 = min(box_r[0], box_i[0]), min(box_r[1], box_i[1])
    x1, y1 = max(box_r[2], box_i[2]), max(box_r[3], box_i[3])
    a = ref[y0:y1, x0:x1]
    b = img[y0:y1, x0:x1]
    if normalise:
        a, b = local_contrast(a), local_contrast(b)
    off = np.array([x0, y0], float)
    p0 = (uv_ref - off).astype(np.float32).reshape(-1, 1, 2)
    p1 = (uv_img_pred - off).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-4)
    win = (window_px, window_px)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, p1.copy(), winSize=win, maxLevel=2, criteria=crit,
                                          flags=flags, minEigThreshold=1e-4)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, p0.copy(), winSize=win, maxLevel=2, criteria=crit,
                                           flags=flags, minEigThreshold=1e-4)
    fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < max_fb_error_px)
    out = p1.reshape(-1, 2).astype(np.float64) + off
    inside = (out[:, 0] >= 0) & (out[:, 1] >= 0) & (out[:, 0] <= img.shape[1] - 1) & (out[:, 1] <= img.shape[0] - 1)
    return out, ok & inside


def _patches(image: Gray, origins: NDArray[np.int64], size: int) -> NDArray[np.float32]:
    """Square patches (N, size, size) with top-left corners origins (N, 2) = (x, y), edge-clamped."""
    h, w = image.shape
    ar = np.arange(size)
    ys = np.clip(origins[:, 1, None] + ar[None], 0, h - 1)
    xs = np.clip(origins[:, 0, None] + ar[None], 0, w - 1)
    out: NDArray[np.float32] = image[ys[:, :, None], xs[:, None, :]].astype(np.float32)
    return out


def _atlas(patches: NDArray[np.float32], cols: int) -> NDArray[np.float32]:
    n, size, _ = patches.shape
    rows = -(-n // cols)
    full = np.zeros((rows * cols, size, size), np.float32)
    full[:n] = patches
    out: NDArray[np.float32] = full.reshape(rows, cols, size, size).transpose(0, 2, 1, 3).reshape(
        rows * size, cols * size)
    return out


def lk_refine_patches(ref: Gray, img: Gray, uv_ref: Array, uv_img_pred: Array, window_px: int = 21,
                      max_fb_error_px: float = 0.1, normalise: bool = True, margin_px: int = 12,
                      ) -> tuple[Array, NDArray[np.bool_]]:
    """Fast path of `lk_refine`: the same LK, run once on an atlas of small per-point patches.

    Each point gets a patch around it in both images; all patches are tiled into one image pair so that a
    single pyramidal LK call tracks every point, and the local-contrast filter (shift-invariant, so both
    images see the same filter) runs on the atlas. The margin keeps the filter (3 sigma = 9 px) from mixing
    neighbouring patches into the window. Cost grows with the number of points, not with the 21 MP frame.
    Predictions must be within a few pixels of the truth.
    """
    n = len(uv_ref)
    if n == 0:
        return np.empty((0, 2)), np.zeros(0, bool)
    size = window_px + 2 * margin_px
    half = size // 2
    o_ref = np.round(uv_ref).astype(np.int64) - half
    o_img = np.round(uv_img_pred).astype(np.int64) - half
    cols = int(np.ceil(np.sqrt(n)))
    fa, fb_ = _atlas(_patches(ref, o_ref, size), cols), _atlas(_patches(img, o_img, size), cols)
    if normalise:
        atlas_a, atlas_b = local_contrast(fa), local_contrast(fb_)
    else:
        atlas_a, atlas_b = fa.astype(np.uint8), fb_.astype(np.uint8)
    k = np.arange(n)
    cell = np.column_stack([(k % cols) * size, (k // cols) * size]).astype(np.float64)
    p0 = (uv_ref - o_ref + cell).astype(np.float32).reshape(-1, 1, 2)
    p1 = (uv_img_pred - o_img + cell).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-4)
    win = (window_px, window_px)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    t1, st1, _ = cv2.calcOpticalFlowPyrLK(atlas_a, atlas_b, p0, p1.copy(), winSize=win, maxLevel=1,
                                          criteria=crit, flags=flags, minEigThreshold=1e-4)
    t0, st2, _ = cv2.calcOpticalFlowPyrLK(atlas_b, atlas_a, t1, p0.copy(), winSize=win, maxLevel=1,
                                          criteria=crit, flags=flags, minEigThreshold=1e-4)
    t1f = t1.reshape(-1, 2).astype(np.float64)
    fb = np.linalg.norm(t0.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
    local = t1f - cell
    inside_patch = np.all((local >= window_px / 2) & (local <= size - 1 - window_px / 2), axis=1)
    out = local + o_img
    h, w = img.shape
    inside = (out[:, 0] >= 0) & (out[:, 1] >= 0) & (out[:, 0] <= w - 1) & (out[:, 1] <= h - 1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < max_fb_error_px) & inside_patch & inside
    return out, ok


def stable_corners(ref: Gray, mask: Gray | None, max_detect_px: int, count: int,
                   min_distance_px: float = 7.0, cache: ReferenceFeatures | None = None) -> Array:
    """Shi-Tomasi corners of the reference (inside the mask) on the reduced level, in full-res pixels.

    They densify the LK refinement beyond the SIFT inliers: more, better-spread points measure the rotation
    (and kappa, which needs points far from the centre) more precisely for nearly no cost. cache: read from
    there when it holds them for this mask and these settings.
    """
    if count <= 0:
        return np.empty((0, 2))

    def corners() -> dict[str, NDArray[Any]]:
        scale = detect_scale_for(ref.shape, max_detect_px)
        small = _reduce(ref, scale)
        m = None
        if mask is not None:
            m = _reduce(_binary(mask), scale)
            m = np.where(m >= 128, 255, 0).astype(np.uint8)
        pts = cv2.goodFeaturesToTrack(small, count, 0.01, min_distance_px, mask=m, blockSize=5)
        if pts is None:
            return {"points": np.empty((0, 2))}
        return {"points": (np.asarray(pts, np.float64).reshape(-1, 2) + 0.5) / scale - 0.5}

    def key() -> dict[str, Any]:
        return {"shape": list(ref.shape), "max_detect_px": max_detect_px, "count": count,
                "min_distance_px": min_distance_px, "mask_sha256": array_sha256(mask)}

    return np.asarray(cached(cache, "corners", key, corners)["points"], np.float64)
