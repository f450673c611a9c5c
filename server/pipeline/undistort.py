"""Resampling maps: undistortion and attitude correction composed into one cv2.remap (DESIGN pipeline 1-2)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.geometry.camera import CameraModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RemapMaps:
    """Float32 source-pixel maps for cv2.remap; output is the undistorted frame of k_new, same size."""

    map_x: NDArray[np.float32]
    map_y: NDArray[np.float32]
    k_new: Array


def resample_maps(model: CameraModel, homography: Array | None = None, k_new: Array | None = None,
                  rows_per_block: int = 512) -> RemapMaps:
    """Maps taking output pixels (undistorted, reference attitude, K = k_new) to source (distorted) pixels.

    homography maps undistorted image pixels to undistorted reference pixels (model.k_matrix frame); for the
    rotation model it is K R K^-1 (seed 002 eq. 4). An output pixel x_out is seen in the image along the
    normalised direction K^-1 H^-1 K K_new^-1 x_out, composed into one 3x3 matrix, then the Brown model gives the
    distorted source pixel: undistortion and attitude correction in one map, so one remap.
    """
    k = model.k_matrix
    k_out = k if k_new is None else np.asarray(k_new, float)
    h_mat = np.eye(3) if homography is None else np.asarray(homography, float)
    # output pixel -> reference undistorted pixel (K) -> image undistorted pixel -> image normalised
    m = np.linalg.inv(k) @ np.linalg.inv(h_mat) @ k @ np.linalg.inv(k_out)
    w, h = model.width_px, model.height_px
    map_x = np.empty((h, w), np.float32)
    map_y = np.empty((h, w), np.float32)
    us = np.arange(w, dtype=np.float64)
    for top in range(0, h, rows_per_block):
        vs = np.arange(top, min(h, top + rows_per_block), dtype=np.float64)
        uu, vv = np.meshgrid(us, vs)
        bx = m[0, 0] * uu + m[0, 1] * vv + m[0, 2]
        by = m[1, 0] * uu + m[1, 1] * vv + m[1, 2]
        bz = m[2, 0] * uu + m[2, 1] * vv + m[2, 2]
        uv = model.normalised_to_pixels(np.stack([bx / bz, by / bz], axis=-1), distort=True)
        map_x[top:top + len(vs)] = uv[..., 0]
        map_y[top:top + len(vs)] = uv[..., 1]
    return RemapMaps(map_x, map_y, k_out)


def undistortion_maps(model: CameraModel) -> RemapMaps:
    """Plain undistortion maps (no rotation); compute once per camera and reuse for every epoch."""
    return resample_maps(model)


def remap(image: NDArray[np.uint8], maps: RemapMaps, interpolation: int = cv2.INTER_CUBIC) -> NDArray[np.uint8]:
    """Apply maps to an image (gray or colour); pixels from outside the source become 0."""
    if image.shape[:2] != maps.map_x.shape:
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]} px, maps are "
                         f"{maps.map_x.shape[1]}x{maps.map_x.shape[0]} px")
    out: NDArray[np.uint8] = np.asarray(cv2.remap(image, maps.map_x, maps.map_y, interpolation,
                                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0), np.uint8)
    return out
