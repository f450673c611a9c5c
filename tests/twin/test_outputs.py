"""The twin folder is in the project's own formats, reproducible, and refuses bad requests cleanly."""

from __future__ import annotations

import hashlib
import json
from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.cli import main as slopewatch
from shared.config import load_config
from shared.config.site import SiteConfig
from shared.twin.api import load_truth, load_twin_config, render_capture, render_scene
from shared.twin.config import scenario_config
from shared.twin.scene import CAMERA_KEYS, build_scene, epoch_state, scene_for
from shared.wire import load_sidecar


def test_folder_layout_and_formats(saxe_dir: Path) -> None:
    cfg = load_twin_config(saxe_dir)
    site = load_config(saxe_dir / "site.toml", SiteConfig)
    assert set(site.cameras) == {"left", "right"}
    for key, cam in site.cameras.items():
        assert cam.station_id == key
        assert (cam.width_px, cam.height_px) == (round(5616 * cfg.scale), round(3744 * cfg.scale))
        assert cam.fx_px == pytest.approx(7800.3 * cfg.scale, rel=0.01)
        assert cam.orientation is not None
        assert {p.camera for p in site.stable_areas} == {"left", "right"}
    assert {p.name for p in site.areas_of_interest} >= {"slope", "lobe-1"}
    assert {vp.zone for vp in site.virtual_points} == {"lobe-1", "stable"}
    assert len(site.control_points) == cfg.control_targets
    near, far = site.depth_range_m
    assert 300 < near < 600 < far < 1500
    for epoch in range(cfg.epochs):
        edir = saxe_dir / "epochs" / f"{epoch:03d}"
        times = {}
        for key in CAMERA_KEYS:
            jpg = edir / f"{key}.jpg"
            sc = load_sidecar((edir / f"{key}.jpg.json").read_bytes())
            data = jpg.read_bytes()
            assert sc.image.sha256 == hashlib.sha256(data).hexdigest()
            assert sc.image.byte_size == len(data)
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            assert (sc.image.width_px, sc.image.height_px) == (img.shape[1], img.shape[0])
            assert sc.station_id == key
            times[key] = sc.captured_at_utc
        assert abs(times["left"] - times["right"]) <= timedelta(seconds=2 * cfg.time_jitter_s)
        arrays, doc = load_truth(saxe_dir, epoch)
        assert doc["format_version"] == 1 and int(arrays["format_version"]) == 1
        nv, nu = len(arrays["v_m"]), len(arrays["u_m"])
        assert arrays["surface_world_m"].shape == (nv, nu, 3)
        assert arrays["dem_w_m"].shape == (nv, nu)
        lagr = arrays["surface_slope_m"]
        uu, vv = np.meshgrid(arrays["u_m"], arrays["v_m"])
        d = arrays["displacement_slope_m"]
        assert np.allclose(lagr[..., 0], uu + d[..., 0], atol=1e-3)
        assert np.allclose(lagr[..., 1], vv + d[..., 1], atol=1e-3)
        assert np.allclose(lagr[..., 2], arrays["reference_w_m"] + d[..., 2], atol=1e-4)
        assert (np.linalg.norm(d, axis=-1)[arrays["moving_weight"] == 0] == 0).all()
        if epoch == 0:
            assert all(doc["rotations"][k][a] == 0.0 for k in CAMERA_KEYS for a in ("omega_deg", "phi_deg"))
            assert doc["max_displacement_m"] == 0.0
    last = load_truth(saxe_dir, cfg.epochs - 1)[1]
    assert last["max_displacement_m"] == pytest.approx(cfg.lobes[0].total_m, rel=1e-3)


def test_dem_matches_lagrangian_surface_on_stable_ground(saxe_dir: Path) -> None:
    arrays, _ = load_truth(saxe_dir, 2)
    stable = arrays["moving_weight"] == 0
    assert np.allclose(arrays["dem_w_m"][stable], arrays["reference_w_m"][stable], atol=1e-5)
    moving = arrays["moving_weight"] > 0.99
    # on the lobe the ground moved: the DEM at a fixed grid point is not the reference height any more
    assert np.abs(arrays["dem_w_m"][moving] - arrays["reference_w_m"][moving]).max() > 0.05


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_scene(tmp_path: Path) -> None:
    render_scene(scenario_config("saxe", seed=3, epochs=2, scale=0.04), tmp_path / "a")
    build_scene.cache_clear()  # rebuild the scene from the seed, not from the process cache
    render_scene(scenario_config("saxe", seed=3, epochs=2, scale=0.04), tmp_path / "b", workers=2)
    render_scene(scenario_config("saxe", seed=4, epochs=2, scale=0.04), tmp_path / "c")
    a, b, c = (_tree_bytes(tmp_path / n) for n in "abc")
    assert a == b
    assert set(a) == set(c)
    assert a["epochs/001/left.jpg"] != c["epochs/001/left.jpg"]
    assert a["site.toml"] != c["site.toml"]


def test_render_capture_on_demand_matches_the_folder(saxe_dir: Path) -> None:
    cap = render_capture(saxe_dir, "right", 1)
    assert cap.jpeg == (saxe_dir / "epochs" / "001" / "right.jpg").read_bytes()
    assert cap.sidecar == load_sidecar((saxe_dir / "epochs" / "001" / "right.jpg.json").read_bytes())
    scene = scene_for(load_twin_config(saxe_dir))
    when = scene.start_utc() + timedelta(hours=24 * 2 + 3)
    cap2 = render_capture(saxe_dir, "left", when)
    assert cap2.epoch == 2 and cap2.sidecar.captured_at_utc == when
    assert cap2.truth["rotation"] == load_truth(saxe_dir, 2)[1]["rotations"]["left"]


def test_scenarios_do_what_they_say() -> None:
    stable = scenario_config("stable", seed=2, epochs=3, scale=0.04)
    assert not stable.lobes
    assert all(max(epoch_state(stable, k).lobe_amplitude_m, default=0.0) == 0.0 for k in range(3))
    saxe = scenario_config("saxe", seed=2, epochs=3, scale=0.04)
    amps = [epoch_state(saxe, k).lobe_amplitude_m[0] for k in range(3)]
    assert amps[0] == 0.0 < amps[1] < amps[2] == saxe.lobes[0].total_m
    assert epoch_state(saxe, 500).lobe_amplitude_m[0] == saxe.lobes[0].total_m  # holds after the series
    fog = scenario_config("fog", seed=2, epochs=2, scale=0.04)
    assert [epoch_state(fog, k).weather for k in range(3)] == ["clear", "fog", "fog"]
    jump = scenario_config("jump", seed=2, epochs=4, scale=0.04)
    before = np.abs(epoch_state(jump, 1).rotation_deg["left"]).max()
    after = np.abs(epoch_state(jump, 2).rotation_deg["left"]).max()
    assert before < 0.05 < 0.1 < after
    # the rotation noise follows the seed's sigma (omega 0.004, phi 0.0022, kappa 0.007 deg)
    rot = np.array([epoch_state(stable, k).rotation_deg[c] for k in range(1, 400) for c in CAMERA_KEYS])
    assert np.allclose(rot.std(axis=0), stable.rotation_sigma_deg, rtol=0.1)


def test_fog_and_snow_flatten_the_picture() -> None:
    """Epoch 0 is clear, epoch 1 in fog (or under snow): the picture loses most of its contrast."""
    from shared.twin.imaging import render_image

    for name, ratio in (("fog", 0.5), ("snow", 0.7)):
        scene = scene_for(scenario_config(name, seed=2, epochs=2, scale=0.04))
        clear, bad = (render_image(scene, "left", k).rgb.mean(axis=2) for k in (0, 1))
        assert bad.std() / bad.mean() < ratio * clear.std() / clear.mean()


def test_cli_renders_and_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    code = slopewatch(["twin", "render", "--out", str(out), "--epochs", "1", "--seed", "5", "--scale", "0.03",
                       "--scenario", "stable", "--light", "morning", "--time-jitter-s", "0.5"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["images"] == 2 and (out / "epochs" / "000" / "left.jpg").is_file()
    written = load_twin_config(out)
    assert (written.light, written.time_jitter_s, written.scenario) == ("morning", 0.5, "stable")
    # an existing, non-empty folder is refused and left alone
    before = _tree_bytes(out)
    assert slopewatch(["twin", "render", "--out", str(out), "--epochs", "1", "--scale", "0.03"]) == 1
    assert "not an empty folder" in capsys.readouterr().err
    assert _tree_bytes(out) == before
    for bad, word in ((["--scenario", "hail"], "scenario"), (["--scale", "2"], "scale"),
                      (["--scale", "-0.5"], "scale"), (["--epochs", "0"], "epochs"),
                      (["--epochs", "-3"], "epochs"), (["--inclination-deg", "80"], "inclination"),
                      (["--time-jitter-s", "-1"], "jitter"), (["--scenario", "jump", "--epochs", "1"], "jump")):
        target = tmp_path / f"bad-{word}"
        assert slopewatch(["twin", "render", "--out", str(target), "--scale", "0.03", *bad]) == 1
        err = capsys.readouterr().err
        assert word in err and bad[-1].lstrip("-") in err, err  # names the option and the bad value
        assert not target.exists()
    assert not list(tmp_path.glob(".*tmp*"))


def test_newer_files_and_bad_requests_are_refused(saxe_dir: Path, tmp_path: Path) -> None:
    from shared.errors import FormatError, SlopewatchError

    newer = tmp_path / "newer"
    newer.mkdir()
    data = json.loads((saxe_dir / "twin.json").read_text())
    data["format_version"] = 99
    (newer / "twin.json").write_text(json.dumps(data))
    with pytest.raises(FormatError, match="format_version"):
        load_twin_config(newer)
    (newer / "truth").mkdir()
    doc = json.loads((saxe_dir / "truth" / "000.json").read_text())
    doc["format_version"] = 99
    (newer / "truth" / "000.json").write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="newer"):
        load_truth(newer, 0)
    with pytest.raises(SlopewatchError, match="unknown camera"):
        render_capture(saxe_dir, "middle", 0)
    with pytest.raises(SlopewatchError, match="negative"):
        render_capture(saxe_dir, "left", -1)


def test_random_box_jumps_are_persistent_and_in_range() -> None:
    """Without noise every jump is a persistent step of 0.02-0.2 deg; the stable scenario never jumps."""
    cfg = scenario_config("saxe", seed=5, epochs=60, scale=0.04)
    cfg.rotation_sigma_deg = (0.0, 0.0, 0.0)
    cfg.jump_probability = 1.0
    for key in CAMERA_KEYS:
        rot = np.array([epoch_state(cfg, k).rotation_deg[key] for k in range(60)])
        steps = np.linalg.norm(np.diff(rot, axis=0), axis=1)
        assert (steps >= cfg.jump_range_deg[0] - 1e-12).all() and (steps <= cfg.jump_range_deg[1] + 1e-12).all()
        assert steps.max() - steps.min() > 0.1  # magnitudes are drawn, not fixed
    stable = scenario_config("stable", seed=5, epochs=60, scale=0.04)
    stable.rotation_sigma_deg = (0.0, 0.0, 0.0)
    assert all(epoch_state(stable, k).rotation_deg[c] == (0.0, 0.0, 0.0) for k in range(60) for c in CAMERA_KEYS)


def test_vegetation_changes_between_epochs_only_where_grass_grows() -> None:
    """At scale 1 the radiance grid is unblurred: grass albedo differs between epochs, rock and scree do not."""
    from shared.twin.imaging import RenderOptions, epoch_radiance

    opts = RenderOptions(shading=False, weather=False)
    for name in ("saxe", "stable"):
        scene = scene_for(scenario_config(name, seed=2, epochs=3, scale=1.0))
        grass = scene.grass.values
        r0, r1, r2 = (epoch_radiance(scene, k, opts)[0].values for k in range(3))
        if name == "stable":
            assert np.array_equal(r0, r1) and np.array_equal(r1, r2)
            continue
        assert np.array_equal(r1[grass == 0], r0[grass == 0])
        lush = grass > 0.8
        assert lush.sum() > 1000
        for a, b in ((r0, r1), (r1, r2)):
            change = np.abs(b[lush] / a[lush] - 1.0)
            assert 0.005 < float(np.mean(change)) < 0.3  # "a little" vegetation change


def test_light_and_exposure_vary() -> None:
    """Morning and afternoon suns light the slope differently; the cameras' exposures differ."""
    from shared.twin.imaging import _irradiance

    cfg = scenario_config("saxe", seed=2, epochs=6, scale=0.04)
    cfg.light = "morning"
    morning = epoch_state(cfg, 1)
    cfg.light = "afternoon"
    afternoon = epoch_state(cfg, 1)
    assert afternoon.sun_azimuth_deg - morning.sun_azimuth_deg > 100.0
    scene = scene_for(cfg)
    irr_m = _irradiance(scene, morning.sun_azimuth_deg, morning.sun_elevation_deg)
    irr_a = _irradiance(scene, afternoon.sun_azimuth_deg, afternoon.sun_elevation_deg)
    assert float(np.mean(np.abs(irr_m - irr_a))) > 0.05
    cfg.light = "alternating"
    assert [epoch_state(cfg, k).sun_azimuth_deg > 180.0 for k in range(4)] == [False, True, False, True]
    gains = np.array([[epoch_state(cfg, k).gain[c] for c in CAMERA_KEYS] for k in range(6)])
    assert (gains[:, 0] != gains[:, 1]).all() and gains.std() > 0.005
    assert (np.abs(np.log(gains)) < 6 * cfg.exposure_sigma).all()
