"""A site.toml for the Belvedere camera 1 targets (tests/data/icepy4d-targets), for the resection tests."""

from __future__ import annotations

from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / "data" / "icepy4d-targets"

SITE = """format_version = 1
site_id = "belvedere"
crs_epsg = 32632

[cameras.cam1]
station_id = "p1"
width_px = 6012
height_px = 4008
fx_px = {f}
fy_px = {f}
cx_px = {cx}
cy_px = {cy}
k1 = {k1}
k2 = {k2}
p1 = {p1}
p2 = {p2}
"""


def belvedere_site(tmp_path: Path) -> Path:
    """Write cam1's calibration (cam1.txt: OpenCV's parameters in its column order) as tmp_path/site.toml."""
    v = [float(x) for x in (DATA / "cam1.txt").read_text().split()]
    p = tmp_path / "site.toml"
    p.write_text(SITE.format(f=v[2], cx=v[4], cy=v[7], k1=v[11], k2=v[12], p1=v[13], p2=v[14]))
    return p
