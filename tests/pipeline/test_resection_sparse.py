"""Resection with sparse or noisy control (issue #29 part 6): outliers among <= 5 points, a surveyed centre."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from server.pipeline.resection import ResectionError, resect
from shared.cli import main
from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw
from tests.pipeline.belvedere_site import DATA, belvedere_site

MODEL = CameraModel(5616, 3744, 7800.0, 7800.0, 2810.0, 1870.0, k1=-0.04, k2=0.08, p1=2e-5, p2=-1e-5)
UTM = np.array([343_800.0, 5_076_300.0, 1_850.0])
CAM1_CENTRE = [151.962, 99.065, 91.643]  # Metashape's, from the repository's config.yaml (see SOURCE.txt)


def _scene(rng: np.random.Generator, n: int) -> tuple[Camera, np.ndarray]:
    """A narrow-angle camera 570 m from a slope, n control points 480-700 m away over the frame."""
    centre = UTM + np.array([0.0, -570.0, -30.0])
    cam = Camera(MODEL, Pose(centre, look_at_r_cw(centre, UTM + rng.normal(0.0, 5.0, 3), 0.01)))
    uv = rng.uniform([200, 200], [5400, 3500], size=(n, 2))
    return cam, centre + cam.rays(uv) * rng.uniform(480.0, 700.0, n)[:, None]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_one_gross_point_among_five_is_flagged_and_does_not_spoil_the_pose(seed: int) -> None:
    """Before #29: no rejection below 6 points, the pose 0.6-4 deg off and every point an 'inlier'."""
    rng = np.random.default_rng(seed)
    cam, xyz = _scene(rng, 5)
    uv = cam.project(xyz) + rng.normal(0.0, 0.5, (5, 2))
    uv[1] += [80.0, -50.0]
    res = resect(xyz, uv, MODEL, sigma_px=0.5)
    assert res.inliers.tolist() == [True, False, True, True, True]
    assert res.method == "leave-1-out"
    norms = np.linalg.norm(res.residuals_px, axis=1)
    assert norms[1] > 50.0 and norms[res.inliers].max() < 2.0
    assert res.rms_px < 1.5 < res.rms_all_px  # inliers only vs every point
    # the attitude error is what the reported covariance says it may be (4 good points: weak, but honest)
    err = _angle_deg(res.pose.r_cw, cam.pose.r_cw)
    sd = res.sigmas
    assert err < 4.0 * np.linalg.norm([sd["omega_deg"], sd["phi_deg"], sd["kappa_deg"]]), (err, sd)
    assert err < 1.0


def test_four_points_with_a_gross_one_are_refused_free_and_resolved_with_the_centre() -> None:
    rng = np.random.default_rng(0)
    cam, xyz = _scene(rng, 4)
    uv = cam.project(xyz) + rng.normal(0.0, 0.5, (4, 2))
    uv[2] += [-60.0, 45.0]
    labels = ["A", "B", "C", "D"]
    with pytest.raises(ResectionError) as exc:
        resect(xyz, uv, MODEL, labels=labels)
    msg = str(exc.value)
    assert "--threshold-px 4" in msg and all(f"{lab} " in msg for lab in labels) and "--fix-centre" in msg
    surveyed = cam.pose.centre_m + np.array([0.02, -0.03, 0.01])
    res = resect(xyz, uv, MODEL, fix_centre_m=surveyed, labels=labels)
    assert res.inliers.tolist() == [True, True, False, True] and res.centre_mode == "fixed"
    np.testing.assert_allclose(res.pose.centre_m, surveyed)
    assert _angle_deg(res.pose.r_cw, cam.pose.r_cw) < 0.02
    assert res.sigmas["x_m"] == 0.0 and res.sigmas["kappa_deg"] > 0.0


def test_surveyed_centre_recovers_attitude_far_better_than_free_6dof() -> None:
    """Sparse (5 points), noisy (1.5 px) control; the centre surveyed to 3 cm (a prism and its eccentricity)."""
    free, fixed, weighted, loose = [], [], [], []
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        cam, xyz = _scene(rng, 5)
        uv = cam.project(xyz) + rng.normal(0.0, 1.5, (5, 2))
        surveyed = cam.pose.centre_m + rng.normal(0.0, 0.03, 3)
        truth = cam.pose.r_cw
        free.append(_angle_deg(resect(xyz, uv, MODEL, sigma_px=1.5).pose.r_cw, truth))
        fixed.append(_angle_deg(resect(xyz, uv, MODEL, fix_centre_m=surveyed, sigma_px=1.5).pose.r_cw, truth))
        w = resect(xyz, uv, MODEL, fix_centre_m=surveyed, centre_sigma_m=0.03, sigma_px=1.5)
        assert w.centre_mode == "weighted" and np.linalg.norm(w.pose.centre_m - surveyed) < 0.2
        weighted.append(_angle_deg(w.pose.r_cw, truth))
        loose.append(_angle_deg(resect(xyz, uv, MODEL, fix_centre_m=surveyed, centre_sigma_m=1e4,
                                       sigma_px=1.5).pose.r_cw, truth))
    assert np.median(fixed) < 0.35 * np.median(free), (np.median(fixed), np.median(free))
    assert np.max(fixed) < 0.5 * np.max(free)
    assert np.median(weighted) < 0.35 * np.median(free)
    # a centre sigma of 10 km says nothing: the weighted solution becomes the free one
    np.testing.assert_allclose(loose, free, rtol=0.05, atol=1e-4)


def test_reported_covariance_describes_the_scatter() -> None:
    z = []
    for seed in range(40):
        rng = np.random.default_rng(500 + seed)
        cam, xyz = _scene(rng, 7)
        uv = cam.project(xyz) + rng.normal(0.0, 1.0, (7, 2))
        res = resect(xyz, uv, MODEL)
        sd = res.sigmas
        d_opk = np.array(res.pose.opk_deg) - np.array(cam.pose.opk_deg)
        d_c = res.pose.centre_m - cam.pose.centre_m
        z.append([*(d_opk / [sd["omega_deg"], sd["phi_deg"], sd["kappa_deg"]]),
                  *(d_c / [sd["x_m"], sd["y_m"], sd["z_m"]])])
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.6) & (rms < 1.8)), rms  # 8 redundant observations: sigma0 itself scatters ~25 %


def test_degenerate_control_is_refused_not_answered_with_nan() -> None:
    rng = np.random.default_rng(4)
    cam, xyz = _scene(rng, 5)
    uv = cam.project(xyz)
    same = np.repeat(xyz[:1], 5, axis=0)  # five labels on one world point
    with pytest.raises(ResectionError):
        resect(same, uv, MODEL)
    with pytest.raises(ResectionError, match="finite"):
        resect(xyz, np.where(np.arange(5)[:, None] == 2, np.nan, uv), MODEL)
    with pytest.raises(ResectionError, match="centre sigma"):
        resect(xyz, uv, MODEL, fix_centre_m=cam.pose.centre_m, centre_sigma_m=0.0)


def _strict_json(text: str) -> dict[str, object]:
    def refuse(name: str) -> object:
        raise AssertionError(f"{name} in the JSON output")
    out: dict[str, object] = json.loads(text, parse_constant=refuse)
    return out


def _gross_f2(tmp_path: Path) -> Path:
    rows = (DATA / "IMG_2637.csv").read_text().splitlines()
    out = [rows[0]]
    for r in rows[1:]:
        lab, x, y = r.split(",")
        out.append(f"{lab},{float(x) + 40.0},{float(y) - 30.0}" if lab == "F2" else r)
    p = tmp_path / "gross.csv"
    p.write_text("\n".join(out) + "\n")
    return p


def test_resect_command_refuses_a_gross_point_among_four_and_fix_centre_finds_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = belvedere_site(tmp_path)
    before = site.read_text()
    base = ["pipeline", "resect", "--site", str(site), "--camera", "cam1", "--gcps", str(DATA / "target_world.csv"),
            "--image-points", str(_gross_f2(tmp_path)), "--json"]
    code = main([*base, "--write"])
    captured = capsys.readouterr()
    assert code == 1 and captured.out == ""
    assert "--threshold-px 4" in captured.err and all(f"{k} " in captured.err for k in ("F2", "F11", "F12", "F13"))
    assert site.read_text() == before  # nothing written on a refusal
    code = main([*base, "--fix-centre", *map(str, CAM1_CENTRE)])
    d = _strict_json(capsys.readouterr().out)
    assert code == 0, d
    points = {p["label"]: p for p in d["points"]}  # type: ignore[attr-defined]
    assert not points["F2"]["inlier"] and all(points[k]["inlier"] for k in ("F11", "F12", "F13"))
    assert points["F2"]["residual_px"] > 30.0
    assert d["centre_mode"] == "fixed" and d["centre_m"] == pytest.approx(CAM1_CENTRE)
    assert d["rms_inliers_px"] < 4.0 < d["rms_all_px"]  # type: ignore[operator]
    cov = d["covariance"]
    assert cov["parameters"] == ["omega_deg", "phi_deg", "kappa_deg", "x_m", "y_m", "z_m"]  # type: ignore[index]
    assert len(cov["matrix"]) == 6 and cov["matrix"][3][3] == 0.0  # type: ignore[index]
    assert d["sigma"]["kappa_deg"] > 0.0  # type: ignore[index]


def test_resect_command_text_output_and_bad_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = belvedere_site(tmp_path)
    base = ["pipeline", "resect", "--site", str(site), "--camera", "cam1", "--gcps", str(DATA / "target_world.csv"),
            "--image-points", str(DATA / "IMG_2637.csv")]
    assert main(base) == 0
    out = capsys.readouterr().out
    assert "over all 4 points" in out and "over 4 inliers" in out and "sigma omega/phi/kappa" in out
    assert main([*base, "--centre-sigma-m", "0.05"]) == 1
    assert "--centre-sigma-m needs --fix-centre" in capsys.readouterr().err
    assert main([*base, "--fix-centre", "151.9", "99.1", "nan"]) == 1
    assert "X Y Z" in capsys.readouterr().err
    assert main([*base, "--fix-centre", *map(str, CAM1_CENTRE), "--centre-sigma-m", "-1"]) == 1
    assert "centre sigma -1" in capsys.readouterr().err
    code = main([*base, "--fix-centre", *map(str, CAM1_CENTRE), "--centre-sigma-m", "0.5", "--json"])
    d = _strict_json(capsys.readouterr().out)
    assert code == 0 and d["centre_mode"] == "weighted"
    assert np.linalg.norm(np.array(d["centre_m"]) - CAM1_CENTRE) < 1.5


@pytest.mark.parametrize(("seed", "noise_px"), [(4015, 0.5), (4058, 1.5)])
def test_four_clean_points_where_sqpnp_alone_lands_on_a_wrong_pose(seed: int, noise_px: float) -> None:
    """Before #29 these poses came out 55 and 162 deg off (SQPnP's answer, refined, no check)."""
    rng = np.random.default_rng(seed)
    cam, xyz = _scene(rng, 4)
    uv = cam.project(xyz) + rng.normal(0.0, noise_px, (4, 2))
    res = resect(xyz, uv, MODEL, sigma_px=noise_px)
    assert res.method == "all points" and res.inliers.all()
    assert _angle_deg(res.pose.r_cw, cam.pose.r_cw) < 1.0  # 4 points at 1.5 px: weak, but not mirrored
    assert np.linalg.norm(res.pose.centre_m - cam.pose.centre_m) < 10.0


def test_many_points_with_a_surveyed_centre_use_ransac_and_flag_the_gross_ones() -> None:
    rng = np.random.default_rng(7)
    cam, xyz = _scene(rng, 12)
    uv = cam.project(xyz) + rng.normal(0.0, 0.7, (12, 2))
    uv[[2, 9]] += [[35.0, -20.0], [-25.0, 50.0]]
    res = resect(xyz, uv, MODEL, fix_centre_m=cam.pose.centre_m + 0.02, sigma_px=0.7)
    assert res.method == "ransac" and res.centre_mode == "fixed"
    assert np.flatnonzero(~res.inliers).tolist() == [2, 9]
    assert _angle_deg(res.pose.r_cw, cam.pose.r_cw) < 0.01
    noise = rng.uniform([0, 0], [5616, 3744], size=(12, 2))  # image points that belong to no pose
    with pytest.raises(ResectionError, match=r"--threshold-px 4: residuals of the fit through all points \(px\): 0 "):
        resect(xyz, noise, MODEL)


def test_a_point_behind_the_camera_is_an_outlier_with_null_residual_in_json() -> None:
    from server.commands.pipeline.resect import resection_report
    from shared.config.site import CameraSection

    rng = np.random.default_rng(11)
    cam, xyz = _scene(rng, 6)
    uv = cam.project(xyz) + rng.normal(0.0, 0.5, (6, 2))
    xyz[4] = cam.pose.centre_m - 300.0 * cam.pose.r_cw[:, 2]  # 300 m behind the camera, seen "in" the frame
    res = resect(xyz, uv, MODEL, sigma_px=0.5)
    assert not res.inliers[4] and res.inliers.sum() == 5
    assert np.isnan(res.residuals_px[4]).all() and np.isfinite(res.rms_all_px)
    section = CameraSection(station_id="p1", width_px=5616, height_px=3744, fx_px=7800.0, fy_px=7800.0,
                            cx_px=2810.0, cy_px=1870.0)
    text = json.dumps(resection_report(res, list("ABCDEF"), MODEL, section), allow_nan=False)
    point = json.loads(text)["points"][4]
    assert point["residual_px"] is None and point["inlier"] is False
