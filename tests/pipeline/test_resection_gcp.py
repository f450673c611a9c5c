"""Space resection from GCPs and prism eccentricity (seed 002 eq. 1): synthetic known answer, real targets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from server.pipeline.eccentricity import centre_from_prism, estimate_eccentricity, prism_position
from server.pipeline.resection import resect
from shared.cli import main
from shared.config.loader import load_config
from shared.config.site import SiteConfig
from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw
from tests.pipeline.belvedere_site import DATA, belvedere_site

MODEL = CameraModel(5616, 3744, 7800.0, 7800.0, 2810.0, 1870.0, k1=-0.04, k2=0.08, p1=2e-5, p2=-1e-5)
UTM = np.array([343_800.0, 5_076_300.0, 1_850.0])


def _scene(rng: np.random.Generator, n: int) -> tuple[Camera, np.ndarray]:
    centre = UTM + np.array([0.0, -570.0, -30.0])
    target = UTM + rng.normal(0.0, 5.0, 3)
    cam = Camera(MODEL, Pose(centre, look_at_r_cw(centre, target, 0.01)))
    uv = rng.uniform([200, 200], [5400, 3500], size=(n, 2))
    rays = cam.rays(uv)
    depth = rng.uniform(480.0, 700.0, n)
    return cam, centre + rays * depth[:, None]


def test_resection_recovers_pose_with_outliers_and_flags_them() -> None:
    rng = np.random.default_rng(0)
    cam, xyz = _scene(rng, 25)
    uv = cam.project(xyz) + rng.normal(0.0, 0.3, (25, 2))
    uv[[3, 11]] += [[40.0, -25.0], [-30.0, 60.0]]
    res = resect(xyz, uv, MODEL, rng=1)
    assert not res.inliers[3] and not res.inliers[11] and res.inliers.sum() == 23
    assert np.linalg.norm(res.pose.centre_m - cam.pose.centre_m) < 1.0
    angle = np.degrees(np.arccos(np.clip((np.trace(res.pose.r_cw.T @ cam.pose.r_cw) - 1) / 2, -1, 1)))
    assert angle < 0.02  # narrow field of view: attitude and centre are strongly correlated
    assert res.rms_px < 0.5
    assert np.hypot(*res.residuals_px[3]) > 20


def test_resection_on_real_belvedere_targets_matches_metashape_centre() -> None:
    vals = [float(v) for v in (DATA / "cam1.txt").read_text().split()]
    k = np.array(vals[2:11]).reshape(3, 3)
    model = CameraModel(int(vals[0]), int(vals[1]), k[0, 0], k[1, 1], k[0, 2], k[1, 2], *vals[11:16])
    world = {r.split(",")[0]: [float(x) for x in r.split(",")[1:]]
             for r in (DATA / "target_world.csv").read_text().splitlines()[1:]}
    img = {r.split(",")[0]: [float(x) for x in r.split(",")[1:]]
           for r in (DATA / "IMG_2637.csv").read_text().splitlines()[1:]}
    labels = sorted(set(world) & set(img))
    res = resect(np.array([world[k] for k in labels]), np.array([img[k] for k in labels]), model)
    assert np.linalg.norm(res.pose.centre_m - [151.962, 99.065, 91.643]) < 1.5
    assert res.rms_px < 1.5


def test_eccentricity_from_seven_poses() -> None:
    rng = np.random.default_rng(2)
    e_true = np.array([0.012, -0.185, -0.043])  # prism on top of the box, a little behind the centre
    poses, prisms = [], []
    for i in range(7):
        centre = UTM + np.array([i * 3.0, -20.0 - 2.0 * i, 1.0])
        pose = Pose(centre, look_at_r_cw(centre, UTM + rng.normal(0, 2.0, 3), 0.05 * (i - 3)))
        poses.append(Pose(pose.centre_m + rng.normal(0, 0.0007, 3), pose.r_cw))
        prisms.append(prism_position(pose, e_true) + rng.normal(0, 0.0007, 3))
    est = estimate_eccentricity(poses, prisms)
    assert np.abs(est.eccentricity_m - e_true).max() < 0.002
    assert np.all(est.sd_m < 0.003) and est.poses == 7
    np.testing.assert_allclose(centre_from_prism(prism_position(poses[0], e_true), poses[0].r_cw, e_true),
                               poses[0].centre_m, atol=1e-9)


def test_resect_command_writes_orientation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = belvedere_site(tmp_path)
    code = main(["pipeline", "resect", "--site", str(site), "--camera", "cam1", "--gcps",
                 str(DATA / "target_world.csv"), "--image-points", str(DATA / "IMG_2637.csv"), "--write", "--json"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert {p["label"] for p in d["points"]} == {"F2", "F11", "F12", "F13"}
    assert all("residual_px" in p for p in d["points"])
    o = load_config(site, SiteConfig).cameras["cam1"].orientation
    assert o is not None and abs(o.x_m - 151.962) < 1.5


def test_resect_and_eccentricity_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = belvedere_site(tmp_path)
    before = site.read_text()
    few = tmp_path / "few.csv"
    few.write_text("label,x,y\nF2,4002.7,3543.0\nF12,1611.3,1420.4\nF13,4671.8,3465.3\n")
    code = main(["pipeline", "resect", "--site", str(site), "--camera", "cam1", "--gcps",
                 str(DATA / "target_world.csv"), "--image-points", str(few), "--write"])
    assert code == 1 and "at least 4" in capsys.readouterr().err
    code = main(["pipeline", "resect", "--site", str(site), "--camera", "cam1", "--gcps",
                 str(DATA / "target_world.csv"), "--image-points", str(DATA / "IMG_2637.csv"), "--scale", "5",
                 "--write"])
    assert code == 1 and "outside" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("label,x,y\nF2,abc,1\n")
    code = main(["pipeline", "eccentricity", "--site", str(site), "--camera", "cam1", "--gcps",
                 str(DATA / "target_world.csv"), "--pose", str(bad), "1", "2", "3", "--write"])
    assert code == 1 and "line 2" in capsys.readouterr().err
    assert site.read_text() == before


def test_eccentricity_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = belvedere_site(tmp_path)
    code = main(["pipeline", "eccentricity", "--site", str(site), "--camera", "cam1", "--gcps",
                 str(DATA / "target_world.csv"), "--pose", str(DATA / "IMG_2637.csv"), "151.9", "99.1", "91.9",
                 "--pose", str(DATA / "IMG_2637.csv"), "151.95", "99.1", "91.85", "--write", "--json"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert len(d["poses"]) == 2 and len(d["eccentricity_m"]) == 3
    sec = load_config(site, SiteConfig).cameras["cam1"]
    assert sec.prism_eccentricity_m is not None
    np.testing.assert_allclose(sec.prism_eccentricity_m, d["eccentricity_m"])
