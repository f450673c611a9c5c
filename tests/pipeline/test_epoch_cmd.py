"""`slopewatch pipeline epoch` on twin pictures: a reference folder, a later epoch measured against it, refusals."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from shared import cli as shared_cli
from shared.config import load_config
from shared.config.site import SiteConfig
from shared.fsutil import atomic_write_text

SCALE = 0.15  # quarter-scale pictures or smaller keep the test fast; the demo runs 0.25


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The saxe scenario's epochs 0 and 3 (the lobe moved about 1.5 m) rendered at SCALE."""
    from shared.twin.api import site_toml_text, write_epoch
    from shared.twin.config import scenario_config
    from shared.twin.scene import scene_for

    root = tmp_path_factory.mktemp("twin")
    scene = scene_for(scenario_config("saxe", seed=0, epochs=4, scale=SCALE))
    atomic_write_text(root / "site.toml", site_toml_text(scene))
    for index in (0, 3):
        write_epoch(scene, root, index)
    return {"root": root, "scene": scene, "site": root / "site.toml"}


def slopewatch(*args: str) -> subprocess.CompletedProcess[str]:
    """The console script's main in this process, its output captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = shared_cli.main(list(args))
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def epoch(twin: dict[str, Any], index: int, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    pics = twin["root"] / "epochs" / f"{index:03d}"
    return slopewatch("pipeline", "epoch", "--site", str(twin["site"]), "--left", str(pics / "left.jpg"),
                      "--right", str(pics / "right.jpg"), "--out", str(out), "--json", *extra)


def truth_m(twin: dict[str, Any], index: int, xyz: np.ndarray) -> np.ndarray:
    scene = twin["scene"]
    disp = scene.displacement(index)
    slope = scene.frame.to_slope(xyz)
    d = disp.sample(slope[:, 0].astype(np.float32), slope[:, 1].astype(np.float32))
    return np.asarray(scene.frame.vectors_to_world(np.asarray(d, np.float64)))


def test_a_later_epoch_is_measured_against_a_reference_folder(twin: dict[str, Any], tmp_path: Path) -> None:
    import rasterio

    ref = tmp_path / "e000"
    proc = epoch(twin, 0, ref)
    assert proc.returncode == 0, proc.stderr
    first = json.loads(proc.stdout)
    assert first["reference"] is True and "change" not in first and first["surface"]["points"] > 10_000
    manifest = json.loads((ref / "epoch.json").read_text())
    assert manifest["format"] == "slopewatch-epoch" and manifest["time_utc"].startswith("2026-05-04")
    assert (ref / "pictures" / "left.jpg").is_file() and (ref / "surface" / "surface.json").is_file()

    later = tmp_path / "e003"
    proc = epoch(twin, 3, later, "--reference-dir", str(ref))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert set(doc["stabilise"]) == {"left", "right"}
    assert all(c["inliers"] >= 50 for c in doc["stabilise"].values())
    site = load_config(twin["site"], SiteConfig)
    where = {vp.id: np.array([vp.x_m, vp.y_m, vp.z_m]) for vp in site.virtual_points}
    lobe = 0
    for row in doc["change"]["virtual_points"]:
        true = float(np.linalg.norm(truth_m(twin, 3, where[row["point"]][None])[0]))
        assert row["magnitude_m"] is not None, row
        # the demo test's tolerance: 3 cm + 5 % of the movement
        assert abs(row["magnitude_m"] - true) < 0.03 + 0.05 * true, (row, true)
        lobe += true > 0.3
    assert lobe >= 3
    with rasterio.open(later / "change" / "difference_map.tif") as ds:
        assert ds.crs.to_epsg() == site.crs_epsg
    later_manifest = json.loads((later / "epoch.json").read_text())
    assert later_manifest["reference"]["time_utc"] == manifest["time_utc"]
    # per-stage times in the epoch's manifest, the change stage's by step and matcher in its report (#25)
    assert set(manifest["timings_s"]) == {"surface"}
    stages = later_manifest["timings_s"]
    assert set(stages) == {"stabilise", "surface", "change"}
    assert {"match_s", "grid_s", "write_s", "total_s"} <= set(stages["surface"])
    change_t = json.loads((later / "change" / "report.json").read_text())["timings_s"]
    assert change_t == stages["change"]
    assert {"read_s", "coregister_s", "mask_s", "relaxation_s", "area_s", "icp_voxels_s", "matchers_s",
            "tracks_s", "write_s", "total_s"} <= set(change_t)
    assert 0 < change_t["matchers_s"] <= change_t["measure_s"] <= change_t["total_s"]


def test_fog_is_rejected_with_exit_3_and_nothing_written(twin: dict[str, Any], tmp_path: Path) -> None:
    ref = tmp_path / "ref"
    assert epoch(twin, 0, ref).returncode == 0
    fog = tmp_path / "fog"
    fog.mkdir()
    src = twin["root"] / "epochs" / "003"
    for key in ("left", "right"):
        picture = cv2.imread(str(src / f"{key}.jpg"))
        haze = cv2.addWeighted(picture, 0.02, np.full_like(picture, 200), 0.98, 0.0)
        cv2.imwrite(str(fog / f"{key}.jpg"), haze, [cv2.IMWRITE_JPEG_QUALITY, 95])
    out = tmp_path / "out"
    proc = slopewatch("pipeline", "epoch", "--site", str(twin["site"]), "--reference-dir", str(ref),
                      "--left", str(fog / "left.jpg"), "--right", str(fog / "right.jpg"), "--out", str(out))
    assert proc.returncode == 3, proc.stderr
    assert "rejected" in proc.stderr and "not stabilised" in proc.stderr
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_bad_input_is_refused_before_computing(twin: dict[str, Any], tmp_path: Path) -> None:
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep").write_text("x")
    proc = epoch(twin, 0, busy)
    assert proc.returncode == 1 and "not an empty folder" in proc.stderr
    assert [p.name for p in busy.iterdir()] == ["keep"]
    proc = epoch(twin, 3, tmp_path / "o", "--reference-dir", str(tmp_path))
    assert proc.returncode == 1 and "no epoch.json" in proc.stderr
    proc = slopewatch("pipeline", "epoch", "--site", str(twin["site"]), "--left", str(tmp_path / "nope.jpg"),
                      "--right", str(tmp_path / "nope.jpg"), "--out", str(tmp_path / "o"))
    assert proc.returncode == 1 and "--left" in proc.stderr and "does not exist" in proc.stderr
    assert not (tmp_path / "o").exists()
