"""Point-cloud and mesh products read back with laspy and a PLY reader: counts, values, CRS, versions."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.pipeline.surface import slope_surface
from server.products import las as las_mod
from server.products import ply as ply_mod
from server.products.las import read_las, write_points_las
from server.products.mesh import write_surface_mesh
from server.products.ply import read_ply, write_points_ply
from server.products.pointcloud_txt import read_points_txt, sidecar_path, write_points_txt
from shared.errors import FormatError
from shared.geometry.slope_frame import SlopeFrame

# coordinates that a millimetre formatter gets wrong first: signs, tiny values, ties (inexact like k + 0.0005 and
# exact like k + 0.0625), UTM eastings and northings, and values where |v| * 1000 is no longer exact in float64
# (1e13 + 11 * 2**-9 is ...0.021484375: its product rounds to ...22 mm while "%.3f" gives .021)
_TRICKY = [0.0, -0.0, 0.0004, -0.0004, 0.0005, -0.0005, 0.0015, 0.0625, -0.0625, 2.675, -2.675, 1.0005, 9.9995,
           0.9995, 99999.9995, 5e6 + 0.0005, 5_123_456.7895, 1e7, -1e7, 1e7 - 0.0005, 123456789.0125, 4.5e11 + 0.0625,
           1e12 + 0.0005, 1e13 + 11 * 2**-9, -(1e13 + 11 * 2**-9), 3e14 + 0.9375, 1e-300, 5e-324]
_HUGE = [1e15, -2e17, 1e300]  # beyond int64 millimetres
_COORDINATE = st.one_of(
    st.sampled_from(_TRICKY + _HUGE),
    st.floats(-1e7, 1e7, allow_nan=False),
    st.floats(-2e-3, 2e-3, allow_nan=False),
    st.floats(4e5, 5e5) | st.floats(5.0e6, 5.2e6),
    st.integers(-10**10, 10**10).map(lambda k: k / 1000 + 0.0005),  # decimal ties, as near as binary gets
    st.integers(-10**12, 10**12).map(lambda k: (2 * k + 1) / 2000),  # k.5 mm: exact ties where (2k+1) % 125 == 0
    st.integers(-10**9, 10**9).map(lambda k: k * 125 / 2000),  # always exact binary ties (or whole millimetres)
)


def _savetxt_bytes(xyz: np.ndarray, rgb: np.ndarray) -> bytes:
    """What the writer produced before the vectorised formatter: np.savetxt of the block."""
    buf = io.StringIO()
    np.savetxt(buf, np.column_stack([xyz, rgb.astype(np.float64)]), fmt=["%.3f", "%.3f", "%.3f", "%d", "%d", "%d"])
    return buf.getvalue().encode("ascii")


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


def test_ply_written_in_chunks_is_the_one_block_file(tmp_path, cloud, monkeypatch):
    xyz, rgb, sigma = cloud
    write_points_ply(tmp_path / "one.ply", xyz, rgb, sigma, comments=["x"])
    monkeypatch.setattr(ply_mod, "CHUNK_POINTS", 777)  # several chunks and a short last one
    write_points_ply(tmp_path / "chunks.ply", xyz, rgb, sigma, comments=["x"])
    assert (tmp_path / "one.ply").read_bytes() == (tmp_path / "chunks.ply").read_bytes()


def _lasdata_file(path, xyz, rgb, sigma, crs_epsg):
    """The writer before chunking: one laspy LasData of the whole cloud (the reference for the bytes)."""
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr
    from rasterio.crs import CRS

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="precision", type=np.float32, description="1-sigma along ray, m"))
    header.generating_software = "slopewatch pointcloud v1"
    header.offsets = np.floor(xyz.min(axis=0))
    header.scales = np.array([0.001] * 3)
    header.vlrs.append(laspy.VLR(user_id="slopewatch", record_id=1, description="format_version", record_data=b"1"))
    header.vlrs.append(WktCoordinateSystemVlr(CRS.from_epsg(crs_epsg).to_wkt()))
    header.global_encoding.wkt = True
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.red, las.green, las.blue = (rgb[:, i].astype(np.uint16) * np.uint16(257) for i in range(3))
    las.precision = sigma
    las.write(str(path))


@pytest.mark.parametrize("chunk", [1 << 20, 999])
def test_las_chunks_give_the_bytes_of_one_lasdata(tmp_path, cloud, monkeypatch, chunk):
    xyz, rgb, sigma = cloud
    monkeypatch.setattr(las_mod, "CHUNK_POINTS", chunk)
    write_points_las(tmp_path / "new.las", xyz, rgb, sigma, crs_epsg=2056)
    _lasdata_file(tmp_path / "old.las", xyz, rgb, sigma, 2056)
    new, old = (tmp_path / "new.las").read_bytes(), (tmp_path / "old.las").read_bytes()
    las, _ = read_las(tmp_path / "new.las")
    start = las.header.offset_to_point_data
    # the header (bounds, counts) and the points byte for byte; the extra-bytes VLR between them holds
    # deprecated fields that laspy leaves uninitialised, whichever way it is written
    assert len(new) == len(old) and new[:375] == old[:375] and new[start:] == old[start:]


def test_las_refuses_coordinates_beyond_its_integers(tmp_path, cloud):
    xyz, rgb, sigma = cloud
    far = xyz.copy()
    far[0, 2] = 5e7  # 50 000 km above the offset: more millimetres than an int32 holds
    with pytest.raises(ValueError, match="do not fit a LAS file"):
        write_points_las(tmp_path / "c.las", far, rgb, sigma, crs_epsg=None)
    assert not list(tmp_path.iterdir())


def test_txt_round_trip_and_sidecar(tmp_path, cloud):
    xyz, rgb, _ = cloud
    write_points_txt(tmp_path / "c.txt", xyz, rgb, crs_epsg=2056, chunk=1234)
    first = (tmp_path / "c.txt").read_text().splitlines()[0].split()
    assert len(first) == 6
    back_xyz, back_rgb = read_points_txt(tmp_path / "c.txt")
    np.testing.assert_allclose(back_xyz, xyz, atol=0.0006)
    np.testing.assert_array_equal(back_rgb, rgb)
    assert '"format_version": 1' in sidecar_path(tmp_path / "c.txt").read_text()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(points=st.lists(st.tuples(_COORDINATE, _COORDINATE, _COORDINATE, st.integers(0, 255), st.integers(0, 255),
                                 st.integers(0, 255)), min_size=1, max_size=40),
       chunk=st.integers(1, 50))
def test_txt_bytes_match_savetxt(tmp_path, points, chunk):
    table = np.array(points, dtype=np.float64)
    xyz, rgb = table[:, :3], table[:, 3:].astype(np.uint8)
    write_points_txt(tmp_path / "c.txt", xyz, rgb, chunk=chunk)
    assert (tmp_path / "c.txt").read_bytes() == _savetxt_bytes(xyz, rgb)


def test_txt_bytes_match_savetxt_on_a_large_random_cloud(tmp_path):
    rng = np.random.default_rng(11)
    n = 120_000
    xyz = np.column_stack([rng.uniform(4e5, 5e5, n), rng.uniform(5.1e6, 5.2e6, n), rng.uniform(1e3, 3e3, n)])
    mixed = np.concatenate([
        rng.uniform(-1e7, 1e7, n), rng.normal(0.0, 1e-3, n), rng.integers(-10**10, 10**10, n) / 1000 + 0.0005,
        rng.integers(-10**9, 10**9, n) * 125 / 2000, rng.integers(-10**7, 10**7, n) / 2000,
        np.round(rng.uniform(-1e4, 1e4, n), 3), rng.choice(_TRICKY, n)])
    xyz = np.concatenate([xyz, rng.permutation(mixed).reshape(-1, 3)])
    rgb = rng.integers(0, 256, xyz.shape, dtype=np.uint8)
    write_points_txt(tmp_path / "c.txt", xyz, rgb, chunk=50_000)
    assert (tmp_path / "c.txt").read_bytes() == _savetxt_bytes(xyz, rgb)
    write_points_txt(tmp_path / "c.txt", xyz[:1000], rgb[:1000].astype(np.float64))  # integral float colours are fine
    assert (tmp_path / "c.txt").read_bytes() == _savetxt_bytes(xyz[:1000], rgb[:1000])


def test_txt_refuses_non_finite_points_and_leaves_nothing(tmp_path, cloud):
    xyz, rgb, _ = cloud
    xyz = xyz.copy()
    xyz[10, 2] = np.nan
    xyz[20] = [np.inf, np.nan, 1.0]
    with pytest.raises(ValueError, match=r"2 of 5000 points have non-finite coordinates"):
        write_points_txt(tmp_path / "c.txt", xyz, rgb)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("bad_rgb", [256, -1, 12.5, np.nan])
def test_txt_refuses_colours_outside_uint8(tmp_path, cloud, bad_rgb):
    xyz, rgb, _ = cloud
    colours = rgb.astype(np.float64)
    colours[3, 1] = bad_rgb
    with pytest.raises(ValueError, match=r"integers 0\.\.255"):
        write_points_txt(tmp_path / "c.txt", xyz, colours)
    assert list(tmp_path.iterdir()) == []


def test_empty_txt_cloud(tmp_path):
    write_points_txt(tmp_path / "c.txt", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert (tmp_path / "c.txt").read_bytes() == b""
    assert '"points": 0' in sidecar_path(tmp_path / "c.txt").read_text()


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
