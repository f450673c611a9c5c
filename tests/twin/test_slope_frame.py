"""Slope-plane frame (seed 000 eqs. 1-3) as used by the twin and its truth files."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.slope_frame import SlopeFrame


@pytest.mark.parametrize(("dip", "facing"), [(30.0, 0.0), (45.0, 160.0), (60.0, 275.0)])
def test_frame_axes_follow_the_seed(dip: float, facing: float) -> None:
    f = SlopeFrame.from_dip(dip, facing, np.array([1000.0, 2000.0, 300.0]))
    xe, ye, ze = f.axes
    assert np.allclose(f.axes @ f.axes.T, np.eye(3), atol=1e-12)
    assert np.allclose(np.cross(xe, ye), ze)  # right-handed
    assert abs(xe[2]) < 1e-12  # along strike: horizontal
    assert ze[2] > 0  # outward normal points up
    assert ye[2] < 0  # Ye points down the dip
    assert f.inclination_deg == pytest.approx(dip)
    horizontal = np.array([ze[0], ze[1]]) / np.hypot(ze[0], ze[1])
    assert np.degrees(np.arctan2(horizontal[0], horizontal[1])) % 360 == pytest.approx(facing % 360)


def test_fit_recovers_a_noisy_plane_and_round_trips() -> None:
    truth = SlopeFrame.from_dip(42.0, 120.0, np.array([0.0, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    uvw = np.column_stack([rng.uniform(-100, 100, 500), rng.uniform(-60, 60, 500), rng.normal(0, 0.2, 500)])
    pts = truth.to_world(uvw)
    fit = SlopeFrame.fit(pts)
    assert fit.inclination_deg == pytest.approx(42.0, abs=0.05)
    assert np.allclose(fit.axes, truth.axes, atol=2e-3)
    assert np.allclose(fit.to_world(fit.to_slope(pts)), pts, atol=1e-9)
    with pytest.raises(ValueError, match="horizontal"):
        SlopeFrame.from_normal(np.array([0.0, 0.0, 1.0]), np.zeros(3))
