"""A rendered textured slope seen by two cameras, with exact truth (small images) for pipeline tests."""

from __future__ import annotations

import cv2
import numpy as np

from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw
from shared.geometry.slope_frame import SlopeFrame

TARGET = np.array([0.0, 550.0, 100.0])


def scene(seed: int = 0) -> tuple[SlopeFrame, np.ndarray, float]:
    """A 50-degree slope facing the cameras, with a random texture image over (u, v) at 0.25 m cells."""
    frame = SlopeFrame.from_dip(50.0, 180.0, TARGET)
    rng = np.random.default_rng(seed)
    cell = 0.25
    tex = rng.uniform(0, 255, (2400, 2400)).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 3.0)
    tex = cv2.normalize(tex, None, 20, 235, cv2.NORM_MINMAX)
    return frame, tex, cell


def cameras() -> tuple[Camera, Camera]:
    model = CameraModel(480, 320, 700.0, 700.0, 241.0, 158.0, -0.03, 0.05, 1e-5, -1e-5, 0.0)
    c_l, c_r = np.array([-75.0, 0.0, 0.0]), np.array([75.0, 0.0, -6.0])
    return (Camera(model, Pose(c_l, look_at_r_cw(c_l, TARGET))),
            Camera(model, Pose(c_r, look_at_r_cw(c_r, TARGET + np.array([2.0, 0.0, 1.0])))))


def render(cam: Camera, frame: SlopeFrame, tex: np.ndarray, cell: float, bump_m: float = 0.0) -> np.ndarray:
    """Ray-cast every pixel onto the plane (optionally displaced along Ze by bump_m) and sample the texture."""
    m = cam.model
    uu, vv = np.meshgrid(np.arange(m.width_px, dtype=float), np.arange(m.height_px, dtype=float))
    rays = cam.rays(np.stack([uu.ravel(), vv.ravel()], 1))
    n = frame.normal
    origin = frame.origin_m + n * bump_m
    t = ((origin - cam.pose.centre_m) @ n) / (rays @ n)
    pts = cam.pose.centre_m + rays * t[:, None]
    uvw = frame.to_slope(pts)
    half = tex.shape[0] * cell / 2
    mx = ((uvw[:, 0] + half) / cell).reshape(uu.shape).astype(np.float32)
    my = ((uvw[:, 1] + half) / cell).reshape(uu.shape).astype(np.float32)
    img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR)
    return np.clip(img, 0, 255).astype(np.uint8)
