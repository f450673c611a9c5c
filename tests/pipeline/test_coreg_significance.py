"""Co-registration applies a shift only when it is significant, and moves the orthoimage only when it agrees."""

from __future__ import annotations

import cv2
import numpy as np
from rasterio.transform import Affine

from server.pipeline.coregister import coregister_dem, ortho_agreement, ortho_shift_px
from server.pipeline.grid import GridGeometry, shift_bilinear
from tests.pipeline.test_coreg import grid_xy, terrain

TR = Affine(1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
SHAPE = (150, 150)
GEOM = GridGeometry(transform=(1, 0, 0, 0, -1, 0), shape=SHAPE)


def _pair(artefact: str, shift: tuple[float, float] = (0.0, 0.0), seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    e, n = grid_xy(TR, SHAPE)
    ref = terrain(e, n) + rng.normal(0, 0.05, SHAPE)
    se, sn = grid_xy(TR, SHAPE, *shift)
    art = {"none": 0.0 * e, "warp": 0.3 * np.sin(e / 40.0) * np.cos(n / 55.0),
           "tilt": 0.002 * e + 0.001 * n}[artefact]
    return ref, terrain(se, sn) + art + rng.normal(0, 0.05, SHAPE)


def _texture(seed: int = 5) -> np.ndarray:
    tex = np.random.default_rng(seed).uniform(0, 255, SHAPE).astype(np.float32)
    return np.asarray(cv2.GaussianBlur(tex, (0, 0), 1.5), float)


def test_a_dem_warp_is_not_taken_for_a_shift() -> None:
    """Issue #29.2: an artefact that Nuth & Kaab reads as a shift is not significant against its own sigma."""
    ref, dem = _pair("warp")
    res = coregister_dem(ref, dem, GEOM)
    sig = res.significance()
    assert res.estimated is not None and (res.estimated.x_px, res.estimated.y_px) != (0.0, 0.0)
    assert (res.fit.x_px, res.fit.y_px) == (0.0, 0.0) and not res.horizontal_applied
    assert sig["horizontal"].startswith("not significant") and sig["sigma_px"]["x"] > 0
    assert res.report()["significance"] == sig
    forced = coregister_dem(ref, dem, GEOM, significance_z=None)  # the behaviour before: applied whatever
    assert forced.fit.x_px == res.estimated.x_px and forced.horizontal_applied


def test_a_real_shift_is_applied_with_its_sigma() -> None:
    ref, dem = _pair("none", (1.4, -0.7))
    res = coregister_dem(ref, dem, GEOM)
    assert res.horizontal_applied and abs(res.fit.x_px - 1.4) < 0.03 and abs(res.fit.y_px + 0.7) < 0.03
    sig = res.significance()
    assert sig["horizontal"] == "applied: significant"
    assert 0 < sig["sigma_px"]["x"] < 0.3 and 0 < sig["sigma_px"]["y"] < 0.3
    assert res.after.nmad < 0.1 < res.before.nmad


def test_the_orthoimage_moves_only_when_its_own_shift_agrees() -> None:
    """A tilted DEM reads as a significant shift; the orthoimages, aligned, say otherwise and stay put."""
    ref, dem = _pair("tilt")
    res = coregister_dem(ref, dem, GEOM)
    assert res.horizontal_applied  # a uniform tilt cannot be told from a shift by the DEM alone
    stable = np.ones(SHAPE, bool)
    ortho = _texture()
    check = ortho_agreement(ortho, ortho.copy(), stable, res.fit)
    assert not check["agrees"] and check["decision"].startswith("orthoimage not moved")
    assert abs(check["ortho_shift_px"]["x"]) < 0.01 and abs(check["ortho_shift_px"]["y"]) < 0.01
    # both truly shifted: the orthoimage's own shift agrees with the DEM's and it moves with it
    ref2, dem2 = _pair("none", (1.4, -0.7))
    res2 = coregister_dem(ref2, dem2, GEOM)
    moved = shift_bilinear(ortho, -1.4, 0.7)  # moved(c, r) = ortho(c + 1.4, r - 0.7): the DEM's convention
    x, y, sigma = ortho_shift_px(ortho, moved, stable)
    assert abs(x - 1.4) < 0.05 and abs(y + 0.7) < 0.05 and sigma < 0.05
    agreed = ortho_agreement(ortho, moved, stable, res2.fit)
    assert agreed["agrees"] and agreed["decision"] == "orthoimage moved with the DEM"


def test_a_shift_hidden_by_a_warp_is_applied_when_the_orthoimages_show_it() -> None:
    """The warp inflates the DEM shift's sigma; the orthoimages measure the same 0.36 px on their own."""
    ref, dem = _pair("warp", (0.3, 0.2), seed=17)
    alone = coregister_dem(ref, dem, GEOM)
    assert not alone.horizontal_applied
    ortho = _texture(8)
    moved = shift_bilinear(ortho, -0.3, -0.2)
    both = coregister_dem(ref, dem, GEOM, orthos=(ortho, moved))
    assert both.horizontal_applied and both.significance()["horizontal"].startswith("applied: the orthoimages")
    assert both.ortho_check is not None and both.ortho_check["agrees"]
    assert abs(both.fit.x_px - 0.3) < 0.05 and abs(both.fit.y_px - 0.2) < 0.05
    # and aligned orthoimages keep a warp-only DEM unshifted
    still = coregister_dem(*_pair("warp"), GEOM, orthos=(ortho, ortho.copy()))
    assert not still.horizontal_applied and still.ortho_check is None
