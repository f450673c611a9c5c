"""Chessboard calibration against OpenCV's own results on its stereo sample, and the calibrate command."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.pipeline.calibration import (
    board_object_points,
    calibrate_intrinsics,
    find_board_corners,
    stereo_calibrate,
)
from shared.cli import main
from shared.config.loader import load_config
from shared.config.site import SiteConfig

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-stereo-chessboard"
IDS = ["01", "02", "03", "04", "05", "06", "07", "08", "09", "11", "12", "13", "14"]


def _corners(side: str) -> list[np.ndarray]:
    out = []
    for i in IDS:
        gray = cv2.imread(str(DATA / f"{side}{i}.jpg"), cv2.IMREAD_GRAYSCALE)
        assert gray is not None
        c = find_board_corners(np.asarray(gray, np.uint8), 9, 6)
        assert c is not None, i
        out.append(c)
    return out


def test_left_intrinsics_match_opencv_reference() -> None:
    fs = cv2.FileStorage(str(DATA / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    k_ref = fs.getNode("camera_matrix").mat()
    d_ref = fs.getNode("distortion_coefficients").mat().ravel()
    obj = board_object_points(9, 6, 0.025)
    cal = calibrate_intrinsics([obj] * 13, _corners("left"), (640, 480))
    m = cal.model
    assert m.fx_px == pytest.approx(k_ref[0, 0], rel=2e-3)
    assert m.fx_px == m.fy_px  # aspect ratio fixed, as in the reference run (flags 2)
    assert abs(m.cx_px - k_ref[0, 2]) < 1.0 and abs(m.cy_px - k_ref[1, 2]) < 1.0
    assert m.k1 == pytest.approx(d_ref[0], abs=0.01)
    assert cal.rms_px < 0.5 and cal.views == 13
    assert max(cal.per_view_rms_px) == pytest.approx(max(cal.per_view_rms_px))


def test_stereo_calibration_rectifies_corners_onto_the_same_rows() -> None:
    obj = board_object_points(9, 6, 0.025)
    left, right = _corners("left"), _corners("right")
    cl = calibrate_intrinsics([obj] * 13, left, (640, 480))
    cr = calibrate_intrinsics([obj] * 13, right, (640, 480))
    st = stereo_calibrate([obj] * 13, left, right, (640, 480), cl.model, cr.model)
    assert 0.05 < st.baseline_m < 0.15 and st.rms_px < 1.0
    t = st.translation_m.reshape(3, 1)
    r1, r2, p1, p2, *_ = cv2.stereoRectify(cl.model.k_matrix, cl.model.dist_coeffs, cr.model.k_matrix,
                                           cr.model.dist_coeffs, (640, 480), st.rotation, t)
    dy = []
    for a, b in zip(left, right, strict=True):
        ua = cv2.undistortPoints(a.reshape(-1, 1, 2), cl.model.k_matrix, cl.model.dist_coeffs, R=r1, P=p1)
        ub = cv2.undistortPoints(b.reshape(-1, 1, 2), cr.model.k_matrix, cr.model.dist_coeffs, R=r2, P=p2)
        dy.append(ua.reshape(-1, 2)[:, 1] - ub.reshape(-1, 2)[:, 1])
    assert float(np.sqrt(np.mean(np.concatenate(dy) ** 2))) < 0.5


def test_calibrate_command_writes_site(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = tmp_path / "site.toml"
    site.write_text('format_version = 1\nsite_id = "lab"\ncrs_epsg = 2056\n\n[cameras.left]\nstation_id = "b1"\n'
                    'width_px = 640\nheight_px = 480\nfx_px = 500.0\nfy_px = 500.0\ncx_px = 320.0\ncy_px = 240.0\n')
    left = [str(DATA / f"left{i}.jpg") for i in IDS]
    right = [str(DATA / f"right{i}.jpg") for i in IDS]
    code = main(["pipeline", "calibrate", "--images", *left, "--right-images", *right, "--square-m", "0.025",
                 "--site", str(site), "--camera", "left", "--right-camera", "right", "--station-id", "b2",
                 "--json"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert d["left"]["views"] == 13 and d["stereo"]["views"] == 13
    cfg = load_config(site, SiteConfig)
    assert cfg.cameras["left"].fx_px == pytest.approx(d["left"]["camera"]["fx_px"])
    assert cfg.cameras["left"].station_id == "b1"
    assert cfg.cameras["right"].station_id == "b2"
    assert tomllib.loads(site.read_text())["format_version"] == 1


def test_calibrate_bad_input_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = tmp_path / "site.toml"
    text = ('format_version = 1\nsite_id = "lab"\ncrs_epsg = 2056\n\n[cameras.left]\nstation_id = "b1"\n'
            'width_px = 640\nheight_px = 480\nfx_px = 500.0\nfy_px = 500.0\ncx_px = 320.0\ncy_px = 240.0\n')
    site.write_text(text)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    # wrong board size: no view has 8x8 inner corners
    code = main(["pipeline", "calibrate", "--images", *[str(DATA / f"left{i}.jpg") for i in IDS[:4]],
                 "--board", "8x8", "--square-m", "0.025", "--site", str(site), "--camera", "left"])
    assert code == 1 and "at least 3" in capsys.readouterr().err
    code = main(["pipeline", "calibrate", "--images", str(tmp_path / "nope.jpg"), "--square-m", "0.025"])
    assert code == 1 and "no such file" in capsys.readouterr().err
    code = main(["pipeline", "calibrate", "--images", str(blank), "--board", "9", "--square-m", "0.025"])
    assert code == 1 and "COLSxROWS" in capsys.readouterr().err
    # a camera not in the site and no station id to create it
    code = main(["pipeline", "calibrate", "--images", *[str(DATA / f"left{i}.jpg") for i in IDS[:5]],
                 "--square-m", "0.025", "--site", str(site), "--camera", "other"])
    assert code == 1 and "station-id" in capsys.readouterr().err
    assert site.read_text() == text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blank.png", "site.toml"]


def _charuco_views(tmp_path: Path, k: np.ndarray, dist: np.ndarray) -> list[str]:
    """A 7x5 ChArUco board (4 cm squares, 3 cm markers) seen from 10 poses by a camera K, dist; PNG paths."""
    from server.pipeline.calibration import charuco_board

    board = charuco_board((7, 5), 0.04, 0.03)
    sheet = board.generateImage((1400, 1000), marginSize=0)
    s = np.diag([0.28 / 1400, 0.20 / 1000, 1.0])  # sheet pixel -> board metres
    paths = []
    tilts = [(0, 0), (28, 0), (-28, 0), (0, 28), (0, -28), (22, 22), (-22, 18), (18, -22), (-15, -15), (30, 10)]
    for i, (ax, ay) in enumerate(tilts):
        r, _ = cv2.Rodrigues(np.radians([ax, ay, 4.0 * i - 15.0]))
        t = np.array([-0.14, -0.10, 0.55 + 0.02 * i])
        # board plane -> undistorted pixels, then the Brown model through a remap of every output pixel
        h = k @ np.column_stack([r[:, 0], r[:, 1], t]) @ s
        uu, vv = np.meshgrid(np.arange(640.0), np.arange(480.0))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        und = cv2.undistortPoints(pts, k, dist, P=k).reshape(-1, 2)  # distorted output px -> ideal px
        src = cv2.perspectiveTransform(und.reshape(-1, 1, 2), np.linalg.inv(h)).reshape(480, 640, 2)
        view = cv2.remap(sheet, src[..., 0].astype(np.float32), src[..., 1].astype(np.float32), cv2.INTER_AREA,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=255)
        p = tmp_path / f"charuco{i:02d}.png"
        cv2.imwrite(str(p), view)
        paths.append(str(p))
    return paths


def test_charuco_calibration_recovers_the_rendering_camera(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    k = np.array([[812.0, 0.0, 327.0], [0.0, 812.0, 236.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
    views = _charuco_views(tmp_path, k, dist)
    code = main(["pipeline", "calibrate", "--images", *views, "--board", "7x5", "--square-m", "0.04",
                 "--charuco-marker-m", "0.03", "--zero-tangential", "--fix-k3", "--json"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    cam = d["left"]["camera"]
    assert d["target"] == "charuco" and d["left"]["views"] >= 8 and d["left"]["rms_px"] < 0.5
    assert cam["fx_px"] == pytest.approx(812.0, rel=0.01)
    assert abs(cam["cx_px"] - 327.0) < 5 and abs(cam["cy_px"] - 236.0) < 5
    assert cam["k1"] == pytest.approx(-0.12, abs=0.03)
    code = main(["pipeline", "calibrate", "--images", *views, "--board", "7x5", "--square-m", "0.04",
                 "--charuco-marker-m", "0.05"])
    assert code == 1 and "smaller than the square" in capsys.readouterr().err
