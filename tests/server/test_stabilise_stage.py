"""The 'stabilise' stage (server.processing.photogrammetry) through the queue: a known box rotation
(H = K R K^-1) lands in the stabilisations table and raises the rotation-jump health alert."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import select

import tests.server.factory as factory
from server.alerts.engine import evaluate
from server.db.models import Alert, Stabilisation
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.worker import process_available
from server.reference import promote_reference
from server.reference_proposal import load_history

W, H, F = 320, 240, 200.0


def scene(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, size=(H // 6, W // 6), dtype=np.uint8)
    image = cv2.resize(base, (W, H), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(image, (3, 3), 0)


def rotated(image: np.ndarray, phi_deg: float) -> np.ndarray:
    k = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    r = cv2.Rodrigues(np.array([0.0, np.radians(phi_deg), 0.0]))[0]
    return cv2.warpPerspective(image, k @ r @ np.linalg.inv(k), (W, H), flags=cv2.INTER_CUBIC,
                               borderMode=cv2.BORDER_REFLECT)


def jpeg(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return bytes(data.tobytes())


def test_known_rotation_is_recovered_and_a_jump_alerts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(factory, "WIDTH", W)
    monkeypatch.setattr(factory, "HEIGHT", H)
    ctx = factory.make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                              processing={"stages": ["verify", "stabilise"]},
                              alerts={"health": {"rotation_jump_deg": 0.05}})
    scenes = {"box-left": scene(1), "box-right": scene(2)}
    for i, phi in enumerate([0.0, 0.0, 0.3]):
        for station, image in scenes.items():
            t = factory.T0 + timedelta(hours=i, seconds=0.3 if "right" in station else 0.0)
            factory.upload(ctx, station, t, i, data=jpeg(rotated(image, phi) if phi else image))
        InboxWatcher(ctx).run_once()
        pair_pending(ctx)
        assert process_available(ctx) == ["done"]
        if i == 0:
            promote_reference(ctx, 1)
    with ctx.sessions() as s:
        rows = {(r.epoch_id, r.camera_key): r for r in s.scalars(select(Stabilisation)).all()}
    assert set(rows) == {(2, "left"), (2, "right"), (3, "left"), (3, "right")}
    # the reference picture's features, computed for epoch 2, are kept in the reference's folder for the next
    kept = ctx.paths.products / "epoch-000001" / "stabilise_reference"
    assert sorted(p.name for p in kept.iterdir()) == ["left.npz", "right.npz"]
    with np.load(kept / "left.npz") as z:
        assert {"gray/gray", "sift-1/points", "sift-1/descriptors", "corners/points"} <= set(z.files)
        assert z["gray/gray"].shape == (H, W)
    with ctx.sessions() as s:
        history = {h.epoch_id: dict(h.inliers) for h in load_history(s, 1)}
    assert history == {e: {k: rows[(e, k)].inliers for k in ("left", "right")} for e in (2, 3)}
    for key in ("left", "right"):
        still, moved = rows[(2, key)], rows[(3, key)]
        assert max(abs(still.omega_deg), abs(still.phi_deg), abs(still.kappa_deg)) < 0.01
        assert abs(abs(moved.phi_deg) - 0.3) < 0.02 and abs(moved.omega_deg) < 0.02 and abs(moved.kappa_deg) < 0.02
        assert moved.inliers >= 50 and moved.residual_rms_px < 0.8
    evaluate(ctx, factory.T0 + timedelta(hours=3))
    with ctx.sessions() as s:
        active = {a.key for a in s.scalars(select(Alert).where(Alert.active.is_(True))).all()}
    assert {"rotation_jump/left", "rotation_jump/right"} <= active
    ctx.close()


def test_corrected_orientation_reproduces_the_box_rotation_homography() -> None:
    """A world point seen by the corrected camera lands where H = K R K^-1 sends it in the reference picture."""
    from server.processing.photogrammetry import corrected_orientation
    from shared.geometry.camera import Camera, CameraModel, Pose
    from shared.geometry.rotation import opk_deg_to_r_cw

    model = CameraModel(1400, 900, 1950.0, 1950.0, 702.0, 451.0)
    orientation = {"x_m": 10.0, "y_m": -20.0, "z_m": 300.0, "omega_deg": 80.0, "phi_deg": -12.0, "kappa_deg": 3.0}
    r_box = cv2.Rodrigues(np.radians([0.02, -0.05, 0.11]))[0]
    corrected = corrected_orientation(orientation, r_box)
    centre = np.array([orientation["x_m"], orientation["y_m"], orientation["z_m"]])
    cams = [Camera(model, Pose(centre, opk_deg_to_r_cw(o["omega_deg"], o["phi_deg"], o["kappa_deg"])))
            for o in (orientation, corrected)]
    ref_cam, img_cam = cams
    rng = np.random.default_rng(3)
    # points in front of the reference camera, 400-700 m along its rays
    rays = ref_cam.rays(np.column_stack([rng.uniform(0, 1400, 20), rng.uniform(0, 900, 20)]))
    points = centre + rays * rng.uniform(400, 700, (20, 1))
    u_ref, u_img = ref_cam.project(points), img_cam.project(points)
    k = model.k_matrix
    mapped = cv2.perspectiveTransform(u_img.reshape(-1, 1, 2), k @ r_box @ np.linalg.inv(k)).reshape(-1, 2)
    assert np.abs(mapped - u_ref).max() < 1e-6
    assert np.abs(u_img - u_ref).max() > 1.0  # the rotation does move the points
    assert corrected["x_m"] == orientation["x_m"]
