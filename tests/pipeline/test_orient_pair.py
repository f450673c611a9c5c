"""Tie points and the two-camera adjustment: poses recovered from GCPs plus ties, `pipeline orient-pair`."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomli_w
from scipy.spatial.transform import Rotation

from server.commands.pipeline._calibration_io import write_orientations
from server.pipeline.pair_adjustment import adjust_pair, midpoint
from server.pipeline.tie_points import affine_tie_points
from server.products.pointcloud_txt import read_points_txt
from shared.cli import main
from shared.errors import SlopewatchError
from shared.geometry.camera import Camera, Pose, orientation_from_pose
from tests.pipeline.rendered_slope import cameras, render, scene

# GCPs on the rendered slope (slope frame u, v in metres), in view of both cameras
GCP_UV = np.array([[-20.0, -12.0], [18.0, -10.0], [-15.0, 14.0], [16.0, 12.0], [0.0, 2.0]])


def _nudged(cam: Camera, shift_m: tuple[float, float, float], turn_deg: tuple[float, float, float]) -> Camera:
    """The camera moved and turned a little: the error a resection from few GCPs leaves."""
    r = Rotation.from_euler("xyz", turn_deg, degrees=True).as_matrix() @ cam.pose.r_cw
    return Camera(cam.model, Pose(cam.pose.centre_m + np.array(shift_m), r))


@pytest.fixture(scope="module")
def rendered():
    frame, tex, cell = scene()
    left, right = cameras()
    gcp = frame.to_world(np.column_stack([GCP_UV, np.zeros(len(GCP_UV))]))
    return frame, left, right, render(left, frame, tex, cell), render(right, frame, tex, cell), gcp


def test_affine_tie_points_lie_on_the_scene(rendered):
    frame, left, right, il, ir, _ = rendered
    ta, tb = affine_tie_points(il, ir)
    assert len(ta) >= 100
    # where each left tie's ray meets the slope, seen by the right camera: its true correspondence (random
    # matches would be hundreds of pixels off)
    rays = left.rays(ta)
    t = ((frame.origin_m - left.pose.centre_m) @ frame.normal) / (rays @ frame.normal)
    err = np.hypot(*(right.project(left.pose.centre_m + rays * t[:, None]) - tb).T)
    assert np.median(err) < 0.6 and np.percentile(err, 90) < 1.5  # SIFT on an aliased texture: ~0.5 px


def test_large_pictures_are_matched_downscaled_and_tied_in_their_own_pixels(rendered):
    frame, left, right, il, ir, _ = rendered
    ta, tb = affine_tie_points(il, ir, max_side_px=max(il.shape[:2]) // 2)
    assert len(ta) >= 50
    assert ta[:, 0].max() > 0.7 * il.shape[1] and tb[:, 0].max() > 0.7 * ir.shape[1]
    rays = left.rays(ta)
    t = ((frame.origin_m - left.pose.centre_m) @ frame.normal) / (rays @ frame.normal)
    err = np.hypot(*(right.project(left.pose.centre_m + rays * t[:, None]) - tb).T)
    assert np.median(err) < 1.2  # twice the full-size figure: matched at half size


def test_affine_tie_points_refuse_a_blank_picture(rendered):
    _, _, _, il, _, _ = rendered
    with pytest.raises(ValueError, match=r"keypoints|matches"):
        affine_tie_points(il, np.full_like(il, 128))


def test_adjustment_recovers_both_poses_and_checks_a_left_out_gcp(rendered):
    frame, left, right, _, _, gcp = rendered
    rng = np.random.default_rng(3)
    ties_world = frame.to_world(np.column_stack([rng.uniform(-25, 25, (300, 2)), rng.uniform(-1, 1, 300)]))
    ta, tb = left.project(ties_world), right.project(ties_world)
    start_l = _nudged(left, (0.5, -0.3, 0.2), (0.05, -0.03, 0.02))
    start_r = _nudged(right, (-1.5, 0.8, 0.4), (-0.04, 0.06, 0.03))
    used = slice(0, 4)
    res = adjust_pair(start_l, start_r, gcp[used], left.project(gcp[used]), right.project(gcp[used]), ta, tb)
    for got, true in ((res.left, left), (res.right, right)):
        assert np.linalg.norm(got.pose.centre_m - true.pose.centre_m) < 0.01
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(got.pose.r_cw @ true.pose.r_cw.T).as_rotvec())) < 1e-3
    assert np.max(res.tie_residual_px) < 0.01 and np.nanmax(np.abs(res.gcp_residual_px)) < 0.01
    check = midpoint(res.left, res.right, left.project(gcp[4:]), right.project(gcp[4:]))
    assert np.linalg.norm(check - gcp[4:]) < 0.01
    # the nudged start is visibly off: the adjustment is doing the work
    assert np.linalg.norm(midpoint(start_l, start_r, left.project(gcp[4:]), right.project(gcp[4:])) - gcp[4:]) > 0.3


def test_adjustment_leaves_out_ties_whose_rays_do_not_meet_in_front(rendered):
    frame, left, right, _, _, gcp = rendered
    rng = np.random.default_rng(5)
    ties_world = frame.to_world(np.column_stack([rng.uniform(-25, 25, (100, 2)), np.zeros(100)]))
    ta, tb = left.project(ties_world), right.project(ties_world)
    # a peak 1000 km away along the left camera's axis, seen half a pixel off: its rays part behind the cameras
    far = left.pose.centre_m + 1e6 * left.pose.r_cw[:, 2]
    ta = np.vstack([ta, left.project(far[None])])
    tb = np.vstack([tb, right.project(far[None]) + np.array([[0.5, 0.0]])])
    res = adjust_pair(left, right, gcp, left.project(gcp), right.project(gcp), ta, tb)
    assert np.isnan(res.tie_xyz_m[-1]).all() and np.isnan(res.tie_residual_px[-1])
    assert np.isfinite(res.tie_xyz_m[:-1]).all() and res.converged
    assert np.linalg.norm(res.right.pose.centre_m - right.pose.centre_m) < 0.01


def test_orientations_are_written_all_or_nothing(rendered, tmp_path):
    _, left, right, _, _, _ = rendered
    p = _write_case(tmp_path, rendered)
    before = p["site"].read_bytes()
    broken = Pose(np.array([np.nan, 0.0, 0.0]), right.pose.r_cw)
    with pytest.raises(SlopewatchError, match="not finite"):
        write_orientations(p["site"], {"left": left.pose, "right": broken})
    assert p["site"].read_bytes() == before
    write_orientations(p["site"], {"left": left.pose, "right": right.pose})
    cams = tomllib.loads(p["site"].read_text())["cameras"]
    assert np.allclose([cams["right"]["orientation"][k] for k in ("x_m", "y_m", "z_m")], right.pose.centre_m)


def test_adjustment_needs_three_gcps_in_both_pictures(rendered):
    _, left, right, _, _, gcp = rendered
    uv_r = right.project(gcp)
    uv_r[1:4] = np.nan  # seen by the left picture only
    ties = np.column_stack([np.linspace(100, 300, 10), np.linspace(100, 200, 10)])
    with pytest.raises(ValueError, match="at least 3 control points"):
        adjust_pair(left, right, gcp, left.project(gcp), uv_r, ties, ties)


def _write_case(tmp: Path, rendered) -> dict[str, Path]:
    _, left, right, il, ir, gcp = rendered
    starts = {"left": _nudged(left, (0.6, -0.4, 0.3), (0.04, -0.05, 0.02)),
              "right": _nudged(right, (-1.2, 0.9, 0.5), (-0.05, 0.04, 0.03))}
    cams = {}
    for key, cam in starts.items():
        m = cam.model
        cams[key] = {"station_id": f"st-{key}", "width_px": m.width_px, "height_px": m.height_px,
                     "fx_px": m.fx_px, "fy_px": m.fy_px, "cx_px": m.cx_px, "cy_px": m.cy_px,
                     "k1": m.k1, "k2": m.k2, "p1": m.p1, "p2": m.p2, "k3": m.k3,
                     "orientation": orientation_from_pose(cam.pose).model_dump()}
    site = tmp / "site.toml"
    site.write_text(tomli_w.dumps({"site_id": "testslope", "crs_epsg": 2056, "depth_range_m": [450.0, 700.0],
                                   "cameras": cams}))
    labels = [f"G{i}" for i in range(len(gcp))]
    paths = {"site": site, "gcps": tmp / "gcps.csv", "left_pts": tmp / "left.csv", "right_pts": tmp / "right.csv",
             "left": tmp / "L.png", "right": tmp / "R.png"}
    rows = "".join(f"{k},{p[0]},{p[1]},{p[2]}\n" for k, p in zip(labels, gcp, strict=True))
    paths["gcps"].write_text("label,X,Y,Z\n" + rows)
    for key, cam in (("left_pts", left), ("right_pts", right)):
        uv = cam.project(gcp)
        rows = "".join(f"{k},{q[0]:.3f},{q[1]:.3f}\n" for k, q in zip(labels, uv, strict=True))
        paths[key].write_text("label,x,y\n" + rows)
    cv2.imwrite(str(paths["left"]), il)
    cv2.imwrite(str(paths["right"]), ir)
    return paths


def _args(p: dict[str, Path]) -> list[str]:
    return ["pipeline", "orient-pair", "--site", str(p["site"]), "--left-camera", "left", "--right-camera", "right",
            "--left", str(p["left"]), "--right", str(p["right"]), "--gcps", str(p["gcps"]),
            "--left-points", str(p["left_pts"]), "--right-points", str(p["right_pts"])]


def test_orient_pair_command_fixes_the_rows_and_writes_the_site(rendered, tmp_path, capsys):
    p = _write_case(tmp_path, rendered)
    code = main([*_args(p), "--check", "G4", "--ties-out", str(tmp_path / "ties.txt"), "--write", "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["row_error_px"]["before"] > 1.0 and out["row_error_px"]["after"] < 0.3
    (check,) = out["check_points"]
    assert check["label"] == "G4" and check["error_3d_m"] < 0.15
    assert [c["label"] for c in out["control_points"]] == ["G0", "G1", "G2", "G3"]
    assert out["tie_points"]["used"] >= 100
    xyz, _ = read_points_txt(tmp_path / "ties.txt")
    assert len(xyz) == out["tie_points"]["used"]
    assert out["converged"]
    written = tomllib.loads(p["site"].read_text())["cameras"]
    for key in ("left", "right"):
        o, rep = written[key]["orientation"], out["cameras"][key]
        assert np.allclose([o["x_m"], o["y_m"], o["z_m"]], rep["centre_m"])
        assert np.allclose([o["omega_deg"], o["phi_deg"], o["kappa_deg"]],
                           [rep["attitude_deg"][k] for k in ("omega", "phi", "kappa")])
        assert rep["moved_m"] > 0.3


def test_orient_pair_command_with_every_gcp_used_has_no_check_points(rendered, tmp_path, capsys):
    p = _write_case(tmp_path, rendered)
    assert main([*_args(p), "--json"]) == 0  # no --check: every GCP in the adjustment, none left to check
    out = json.loads(capsys.readouterr().out)
    assert out["check_points"] == []
    assert [c["label"] for c in out["control_points"]] == ["G0", "G1", "G2", "G3", "G4"]
    assert out["row_error_px"]["after"] < 0.3


@pytest.mark.parametrize(("extra", "message"), [
    (["--check", "G9"], "not among the GCPs seen in both pictures"),
    (["--check", "G3", "--right-points", "RIGHT_WITHOUT_G3"], "not among the GCPs seen in both pictures"),
    (["--tie-sigma-px", "0"], "expected positive standard deviations"),
    (["--gcp-sigma-px", "inf"], "expected positive standard deviations"),
    (["--right-camera", "left"], "are both 'left'"),
    (["--check", "G0", "--check", "G1", "--check", "G2"], "at least 3 are needed"),
    (["--ties-out", "/nonexistent/ties.txt"], "its folder does not exist"),
    (["--left-camera", "nope"], "camera 'nope'"),
])
def test_orient_pair_command_refuses_bad_input(rendered, tmp_path, capsys, extra, message):
    p = _write_case(tmp_path, rendered)
    without = tmp_path / "right_without_g3.csv"
    without.write_text("".join(ln + "\n" for ln in p["right_pts"].read_text().splitlines() if not ln.startswith("G3")))
    extra = [str(without) if e == "RIGHT_WITHOUT_G3" else e for e in extra]
    before = p["site"].read_bytes()
    assert main([*_args(p), *extra, "--write"]) == 1
    assert message in capsys.readouterr().err
    assert p["site"].read_bytes() == before
