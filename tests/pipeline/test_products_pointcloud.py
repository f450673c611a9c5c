"""Point-cloud and mesh products read back with laspy and a PLY reader: counts, values, CRS, versions."""

from __future__ import annotations

import numpy as np
import pytest

from server.pipeline.surface import slope_surface
from server.products import las as las_mod
from server.products import ply as ply_mod
from server.products.las import read_las, write_points_las
from server.products.mesh import write_surface_mesh
from server.products.ply import read_ply, write_points_ply
from server.products.pointcloud_txt import read_points_txt, sidecar_path, write_points_txt
from shared.errors import FormatError
from shared.geometry.slope_frame import SlopeFrame


@pytest.fixture
def cloud():
    rng = np.random.default_rng(4)
    n = 5000
    xyz = np.column_stack([rng.uniform(2_600_000, 2_600_100, n), rng.uniform(1_200_000, 1_200_080, n),
                           rng.uniform(1500, 1600, n)])
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    sigma = rng.uniform(0.01, 0.1, n).astype(np.float32)
    return xyz, rgb, sigma


def test_ply_points_round_trip(tmp_path, cloud):
    xyz, rgb, sigma = cloud
    write_points_ply(tmp_path / "c.ply", xyz, rgb, sigma, comments=["crs EPSG:2056"])
    back = read_ply(tmp_path / "c.ply")
    v = back.elements["vertex"]
    assert len(v) == len(xyz) and back.format_name == "pointcloud" and back.format_version == 1
    np.testing.assert_array_equal(np.column_stack([v["x"], v["y"], v["z"]]), xyz)
    np.testing.assert_array_equal(np.column_stack([v["red"], v["green"], v["blue"]]), rgb)
    np.testing.assert_array_equal(v["precision"], sigma)
    assert "crs EPSG:2056" in back.comments
    assert not list(tmp_path.glob(".*tmp*"))


def test_newer_ply_is_refused(tmp_path, cloud, monkeypatch):
    xyz, rgb, sigma = cloud
    monkeypatch.setattr(ply_mod, "FORMAT_VERSION", 99)
    write_points_ply(tmp_path / "c.ply", xyz, rgb, sigma)
    monkeypatch.setattr(ply_mod, "FORMAT_VERSION", 1)
    with pytest.raises(FormatError, match="newer"):
        read_ply(tmp_path / "c.ply")


def test_las_round_trip_with_crs(tmp_path, cloud):
    xyz, rgb, sigma = cloud
    write_points_las(tmp_path / "c.las", xyz, rgb, sigma, crs_epsg=2056)
    las, epsg = read_las(tmp_path / "c.las")
    assert epsg == 2056
    assert las.header.point_count == len(xyz)
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), xyz, atol=0.0006)
    np.testing.assert_array_equal(np.asarray(las.red) // 257, rgb[:, 0])
    np.testing.assert_allclose(np.asarray(las.precision), sigma)
    np.testing.assert_allclose(las.header.mins, xyz.min(axis=0), atol=0.001)


def test_newer_las_is_refused(tmp_path, cloud, monkeypatch):
    xyz, rgb, sigma = cloud
    monkeypatch.setattr(las_mod, "FORMAT_VERSION", 7)
    write_points_las(tmp_path / "c.las", xyz, rgb, sigma, crs_epsg=None)
    monkeypatch.setattr(las_mod, "FORMAT_VERSION", 1)
    with pytest.raises(FormatError, match="newer"):
        read_las(tmp_path / "c.las")


def test_txt_round_trip_and_sidecar(tmp_path, cloud):
    xyz, rgb, _ = cloud
    write_points_txt(tmp_path / "c.txt", xyz, rgb, crs_epsg=2056, chunk=1234)
    first = (tmp_path / "c.txt").read_text().splitlines()[0].split()
    assert len(first) == 6
    back_xyz, back_rgb = read_points_txt(tmp_path / "c.txt")
    np.testing.assert_allclose(back_xyz, xyz, atol=0.0006)
    np.testing.assert_array_equal(back_rgb, rgb)
    assert '"format_version": 1' in sidecar_path(tmp_path / "c.txt").read_text()


def test_mesh_ply_round_trip(tmp_path):
    frame = SlopeFrame.from_dip(40.0, 90.0, np.array([0.0, 0.0, 100.0]))
    rng = np.random.default_rng(5)
    uvw = np.column_stack([rng.uniform(0, 20, 4000), rng.uniform(0, 20, 4000), np.zeros(4000)])
    xyz = frame.to_world(uvw)
    grid = slope_surface(xyz, np.ones(4000, np.float32), np.full((4000, 3), 90, np.uint8), frame, 1.0)
    nv, nf = write_surface_mesh(tmp_path / "m.ply", grid)
    back = read_ply(tmp_path / "m.ply")
    assert back.format_name == "mesh" and len(back.elements["vertex"]) == nv
    assert back.faces is not None and back.faces.shape == (nf, 3) and nf > 0
    assert back.faces.max() < nv
    v = back.elements["vertex"]
    assert np.abs(frame.to_slope(np.column_stack([v["x"], v["y"], v["z"]]))[:, 2]).max() < 1e-9


def test_failed_write_leaves_nothing(tmp_path, cloud):
    xyz, rgb, sigma = cloud
    with pytest.raises(ValueError):
        write_points_ply(tmp_path / "c.ply", xyz, rgb[:10], sigma)
    assert list(tmp_path.iterdir()) == []
