"""Reference management (seed 002 sect. 3.2): chains, accumulated rotation and uncertainty, proposals."""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from server.pipeline.references import (
    EpochOutcome,
    ReferenceSet,
    SelectionPolicy,
    child_reference,
    master_reference,
    promote,
    propose_reference,
    rank_references,
    time_of_day_gap_min,
    to_master,
)
from server.pipeline.rotation_solver import rotvec_to_matrix
from shared.cli import main
from shared.errors import FormatError
from shared.geometry.rotation import small_rotation_cam

T0 = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
COV = np.diag([1e-10, 1e-10, 4e-10])  # (1e-5 rad)^2 ...


def rot(*deg: float) -> np.ndarray:
    return small_rotation_cam(*(math.radians(d) for d in deg))


def test_chain_composes_rotations_and_adds_covariance() -> None:
    m = master_reference("m", T0, inliers=900)
    r1 = rot(0.1, 0.0, 0.0)
    r2 = rot(0.0, 0.2, -0.05)
    a = child_reference(m, "a", T0 + timedelta(days=30), r1, COV, 500)
    b = child_reference(a, "b", T0 + timedelta(days=60), r2, COV, 400)
    np.testing.assert_allclose(b.rotation_to_master, r1 @ r2, atol=1e-15)
    assert b.depth == 2 and b.parent_id == "a"
    # variances add along the chain (rotated into the master frame)
    np.testing.assert_allclose(np.trace(b.covariance_rad2), 2 * np.trace(COV), rtol=1e-12)
    refs = ReferenceSet("left", (m, a, b))
    assert [r.id for r in refs.chain("b")] == ["m", "a", "b"]
    # an image stabilised against b: its rotation to the master, with three links of uncertainty
    r_img = rot(0.01, 0.01, 0.01)
    r, cov = to_master(b, r_img, COV)
    np.testing.assert_allclose(r, r1 @ r2 @ r_img, atol=1e-15)
    assert np.trace(cov) == pytest.approx(3 * np.trace(COV))


def test_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(0)
    m = master_reference("m", T0)
    r1, r2 = rot(5.0, -3.0, 20.0), rot(1.0, 2.0, 3.0)
    c1, c2 = np.diag([1e-8, 4e-8, 1e-8]), np.diag([9e-8, 1e-8, 1e-8])
    b = child_reference(child_reference(m, "a", T0, r1, c1, 1), "b", T0, r2, c2, 1)
    ws = []
    for _ in range(4000):
        e1 = rotvec_to_matrix(rng.multivariate_normal(np.zeros(3), c1)) @ r1
        e2 = rotvec_to_matrix(rng.multivariate_normal(np.zeros(3), c2)) @ r2
        d = (e1 @ e2) @ b.rotation_to_master.T
        ws.append([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    emp = np.cov(np.array(ws).T / 2.0)
    np.testing.assert_allclose(emp, b.covariance_rad2, atol=0.1 * np.max(b.covariance_rad2))


def test_ranking_prefers_same_time_of_day_then_lower_uncertainty() -> None:
    m = master_reference("m", T0)  # noon
    morning = child_reference(m, "morning", T0.replace(hour=8), rot(0.01, 0, 0), COV, 500)
    noon2 = child_reference(m, "noon2", T0 + timedelta(days=40, minutes=20), rot(0.01, 0, 0), COV, 500)
    refs = ReferenceSet("left", (m, morning, noon2))
    policy = SelectionPolicy()
    at_noon = rank_references(refs, T0 + timedelta(days=50, minutes=10), policy)
    assert [r.id for r in at_noon] == ["m", "noon2", "morning"]
    at_8 = rank_references(refs, T0 + timedelta(days=50, hours=-4, minutes=5), policy)
    assert at_8[0].id == "morning"
    assert time_of_day_gap_min(T0.replace(hour=23, minute=50), T0.replace(hour=0, minute=10)) == 20.0


def _history(ref: str, inliers: list[int], start_day: int = 1) -> list[EpochOutcome]:
    return [EpochOutcome(f"e{start_day + i}", T0 + timedelta(days=start_day + i), ref, "ok", n,
                         rot(0.001 * i, 0, 0), COV) for i, n in enumerate(inliers)]


def test_proposal_when_inliers_decay_and_promotion_chains_it() -> None:
    m = master_reference("m", T0, inliers=1000)
    refs = ReferenceSet("left", (m,))
    policy = SelectionPolicy(decay_fraction=0.5, min_inliers=60, recent_epochs=3)
    assert propose_reference(refs, _history("m", [950, 900, 880, 870]), policy) is None
    hist = _history("m", [950, 700, 450, 420, 400])
    prop = propose_reference(refs, hist, policy)
    assert prop is not None and prop.epoch_id == "e5" and prop.parent_id == "m"
    assert "50%" in prop.reason
    refs2 = promote(refs, prop, hist)
    new = refs2.by_id("e5")
    np.testing.assert_allclose(new.rotation_to_master, hist[-1].rotation_to_reference)
    assert new.inliers_at_creation == 400 and new.depth == 1
    # rejected epochs (fog) do not trigger anything
    foggy = [*_history("m", [950, 940]), EpochOutcome("f", T0 + timedelta(days=9), "m", "rejected", 3,
                                                      np.eye(3), COV)]
    assert propose_reference(refs, foggy, policy) is None
    with pytest.raises(ValueError, match="already exists"):
        promote(refs2, prop, hist)


def test_proposal_warns_when_chain_uncertainty_too_large() -> None:
    big = np.diag([1e-9, 1e-9, (math.radians(0.003)) ** 2])
    m = master_reference("m", T0, inliers=1000)
    a = child_reference(m, "a", T0, np.eye(3), big, 100)
    refs = ReferenceSet("left", (m, a))
    prop = propose_reference(refs, _history("a", [40, 40, 40]), SelectionPolicy())
    assert prop is not None and "re-survey" in prop.reason


def test_serialisation_round_trip_and_newer_format_refused() -> None:
    m = master_reference("m", T0, 10)
    refs = ReferenceSet("left", (m, child_reference(m, "a", T0, rot(0.1, 0.2, 0.3), COV, 5)))
    back = ReferenceSet.from_dict(refs.to_dict())
    np.testing.assert_allclose(back.by_id("a").rotation_to_master, refs.by_id("a").rotation_to_master)
    assert back.by_id("a").captured_utc == T0
    d = refs.to_dict()
    d["format_version"] = 99
    with pytest.raises(FormatError, match="newer"):
        ReferenceSet.from_dict(d, "refs.json")


def test_reference_command_init_promote_show(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path
    f = d / "left-refs.json"
    assert main(["pipeline", "reference", "init", "--file", str(f), "--camera", "left", "--id", "e000",
                 "--captured-utc", "2026-05-01T12:00:00Z"]) == 0
    capsys.readouterr()
    r = rot(0.01, -0.02, 0.03)
    stab = {"verdict": "ok", "rotation": r.tolist(), "inliers": 800,
            "rotation_sigma_deg": {"omega": 0.0001, "phi": 0.0001, "kappa": 0.0003}}
    (d / "s.json").write_text(json.dumps(stab))
    assert main(["pipeline", "reference", "promote", "--file", str(f), "--id", "e040", "--parent", "e000",
                 "--captured-utc", "2026-06-10T12:05:00Z", "--stabilisation", str(d / "s.json")]) == 0
    capsys.readouterr()
    assert main(["pipeline", "reference", "show", "--file", str(f), "--at", "2026-07-01T12:10:00Z",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [x["id"] for x in out["references"]] == ["e000", "e040"]
    assert out["references"][1]["sigma_deg"][2] == pytest.approx(0.0003)
    refs = ReferenceSet.from_dict(json.loads(f.read_text()))
    np.testing.assert_allclose(refs.by_id("e040").rotation_to_master, r)
    before = f.read_text()
    # refused: init over an existing file, a rejected stabilisation, an unknown parent, a duplicate id
    assert main(["pipeline", "reference", "init", "--file", str(f), "--camera", "left", "--id", "x",
                 "--captured-utc", "2026-05-01T12:00:00Z"]) == 1
    (d / "bad.json").write_text(json.dumps({**stab, "verdict": "rejected", "reason": "fog"}))
    assert main(["pipeline", "reference", "promote", "--file", str(f), "--id", "e050", "--parent", "e040",
                 "--captured-utc", "2026-06-20T12:00:00Z", "--stabilisation", str(d / "bad.json")]) == 1
    assert main(["pipeline", "reference", "promote", "--file", str(f), "--id", "e050", "--parent", "nope",
                 "--captured-utc", "2026-06-20T12:00:00Z", "--stabilisation", str(d / "s.json")]) == 1
    assert main(["pipeline", "reference", "promote", "--file", str(f), "--id", "e040", "--parent", "e000",
                 "--captured-utc", "2026-06-20T12:00:00Z", "--stabilisation", str(d / "s.json")]) == 1
    err = capsys.readouterr().err
    assert "exists already" in err and "fog" in err and "nope" in err and "already exists" in err
    assert f.read_text() == before
