"""Orthoimage of a surface grid by back-projection: each measured cell centre sampled in the rectified left picture.

The grid stage's own orthoimage is the mean colour of the points that fell into a cell: which pixels those are
changes with the surface and the matching holes, so the same ground gets a slightly different colour in every
epoch. Projecting the cell centre (at the cell's height) into the picture and sampling it there is the
photogrammetric orthophoto: a fixed resampling of the picture, the same for every epoch up to the surface's own
change. The picture is first low-passed by a Gaussian of the width of a box one cell footprint wide (sigma =
footprint / sqrt(12)), so that a cell still shows the average of its ground rather than one aliased pixel.
Full-res twin, `saxe` scenario, seed 000 matcher (eqs. 7-17) on the orthoimages: epoch 1 vectors of 0.1-0.5 m
2.40 -> 2.17 cm RMS (573 -> 579 vectors), epoch 2 (moves up to 1.5 m) 4.3 -> 3.0 cm (29 -> 39 vectors).
Only cells holding points are sampled: a cell without points may be hidden from the left camera.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from server.pipeline.rectify import Rectification
from server.pipeline.surface import SurfaceGrid

U8 = NDArray[np.uint8]
MAP_WIDTH = 4096  # cv2.remap maps are limited to 32767 px a side: the samples go in rows of this width


def footprint_blur(image: U8, footprint_px: float) -> U8:
    """The picture low-passed like a box footprint_px wide (Gaussian sigma = footprint / sqrt(12))."""
    sigma = footprint_px / math.sqrt(12.0)
    if sigma < 0.3:  # under a pixel: nothing to average
        return image
    return np.asarray(cv2.GaussianBlur(image, (0, 0), sigma), np.uint8)


def projected_ortho(grid: SurfaceGrid, rect: Rectification, blurred_left: U8) -> U8:
    """RGB orthoimage (rows, cols, 3) of grid sampled in the (footprint-blurred, BGR or grey) rectified left image."""
    xyz, valid = grid.cell_centres_world()
    valid &= grid.count > 0
    out = np.zeros_like(grid.ortho_rgb)
    n = int(valid.sum())
    if n == 0:
        return out
    uv = rect.rect_camera("left").project(xyz[valid], distort=False)
    rows = -(-n // MAP_WIDTH)
    mx = np.full(rows * MAP_WIDTH, -1.0, np.float32)
    my = np.full(rows * MAP_WIDTH, -1.0, np.float32)
    mx[:n], my[:n] = uv[:, 0], uv[:, 1]
    sampled = cv2.remap(blurred_left, mx.reshape(rows, MAP_WIDTH), my.reshape(rows, MAP_WIDTH), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    flat = np.asarray(sampled).reshape(rows * MAP_WIDTH, -1)[:n]
    out[valid] = np.repeat(flat, 3, axis=1) if flat.shape[1] == 1 else flat[:, ::-1]  # BGR -> RGB
    return out
