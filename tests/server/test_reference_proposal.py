"""Reference proposal (issue 4): decaying stabilisation inliers against the reference propose a newer epoch."""

from __future__ import annotations

import json
from datetime import timedelta
from pathlib import Path

import pytest

from server.context import ServerContext
from server.db.models import Epoch, Stabilisation, StageRun
from server.db.session import transaction
from server.pipeline.references import SelectionPolicy
from server.reference import promote_reference
from server.reference_proposal import EpochInliers, decide_reference, reference_proposal
from shared.cli import main
from tests.server.factory import T0, make_server

CAMERAS = ["left", "right"]


def _history(left: list[int], right: list[int] | None = None, first_id: int = 2) -> list[EpochInliers]:
    right = right if right is not None else [400] * len(left)
    return [EpochInliers(first_id + i, T0 + timedelta(days=i + 1), {"left": a, "right": b}, True)
            for i, (a, b) in enumerate(zip(left, right, strict=True))]


def test_holding_inliers_give_no_proposal() -> None:
    d = decide_reference(1, CAMERAS, _history([200, 210, 190, 180, 150, 120]))
    assert d.epoch_id is None and d.reason.startswith("no proposal: inliers hold")
    assert "median inliers 150" in d.reason and "baseline 200" in d.reason


def test_decay_below_the_fraction_of_the_baseline_proposes_the_latest_epoch() -> None:
    d = decide_reference(1, CAMERAS, _history([200, 210, 190, 120, 95, 90]))
    assert d.epoch_id == 7
    assert "camera 'left': median inliers 95 over the last 3 epochs vs baseline 200" in d.reason
    assert "< 0.5 x baseline = 100" in d.reason and "camera 'right'" not in d.reason


def test_falling_below_min_inliers_proposes_even_without_a_large_decay() -> None:
    d = decide_reference(1, CAMERAS, _history([400] * 6, [70, 65, 60, 55, 50, 45]))
    assert d.epoch_id == 7 and "camera 'right': median inliers 50" in d.reason and "< min_inliers 60" in d.reason


def test_policy_thresholds_are_used() -> None:
    h = _history([200, 210, 190, 150, 140, 130])
    assert decide_reference(1, CAMERAS, h).epoch_id is None
    assert decide_reference(1, CAMERAS, h, SelectionPolicy(decay_fraction=0.8)).epoch_id == 7


def test_too_few_epochs_or_no_reference_give_no_proposal() -> None:
    d = decide_reference(1, CAMERAS, _history([10, 10]))
    assert d.epoch_id is None and "2 epoch(s)" in d.reason and "3 needed" in d.reason
    assert decide_reference(None, CAMERAS, _history([10] * 6)).epoch_id is None


def test_epochs_missing_a_camera_or_unpromotable_are_not_candidates() -> None:
    h = _history([200, 210, 190, 60, 50, 40])
    h[-1] = EpochInliers(7, h[-1].t_utc, {"left": 40}, True)
    h[-2] = EpochInliers(6, h[-2].t_utc, h[-2].inliers, False)
    d = decide_reference(1, CAMERAS, h)
    assert d.epoch_id == 5 and "median inliers 60" in d.reason


def test_no_proposal_when_the_candidate_is_already_the_reference() -> None:
    d = decide_reference(7, CAMERAS, _history([200, 210, 190, 120, 95, 90]))
    assert d.epoch_id is None and "epoch 7 is already the reference" in d.reason


def _add_epoch(ctx: ServerContext, day: int, inliers: int | None, reference: int | None) -> int:
    """An epoch processed at T0 + day; with stabilisation rows (both cameras) against reference when inliers."""
    t = T0 + timedelta(days=day)
    with transaction(ctx.sessions) as s:
        epoch = Epoch(t_utc=t, complete=True, state="done", is_reference=False, created_at=t, processed_at=t)
        s.add(epoch)
        s.flush()
        qc = {"skipped": "reference epoch"} if reference is None else {"model": "rotation",
                                                                       "reference_epoch_id": reference}
        s.add(StageRun(epoch_id=epoch.id, stage="stabilise", attempt=1, status="done", started_at=t, qc=qc))
        if inliers is not None:
            for cam in CAMERAS:
                s.add(Stabilisation(epoch_id=epoch.id, camera_key=cam, omega_deg=0.0, phi_deg=0.0, kappa_deg=0.0,
                                    inliers=inliers, residual_rms_px=0.3))
        return int(epoch.id)


def _show(ctx: ServerContext, capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    assert main(["server", "reference", "show", "--config", str(ctx.config_path)]) == 0
    out: dict[str, object] = json.loads(capsys.readouterr().out)
    return out


def test_decaying_stabilisations_in_the_database_propose_and_promotion_clears(
        tmp_path: Path, db_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    ctx = make_server(tmp_path, db_url)
    try:
        ref = _add_epoch(ctx, 0, None, None)
        promote_reference(ctx, ref)
        for day, n in enumerate([300, 310, 290, 280], start=1):
            _add_epoch(ctx, day, n, ref)
        shown = _show(ctx, capsys)
        assert shown["reference_epoch_id"] == ref and shown["proposed_reference"] is None
        assert str(shown["proposal"]).startswith("no proposal: inliers hold")
        other = _add_epoch(ctx, 10, 20, ref + 1000)  # against another reference: not counted
        last = [_add_epoch(ctx, day, n, ref) for day, n in [(5, 140), (6, 130), (7, 120)]]
        assert other not in last
        decision = reference_proposal(ctx)
        assert decision.epoch_id == last[-1]
        assert "median inliers 130 over the last 3 epochs vs baseline 300" in decision.reason
        assert "< 0.5 x baseline = 150" in decision.reason
        shown = _show(ctx, capsys)
        assert shown["proposed_reference"] == last[-1] and shown["proposal"] == decision.reason
        promote_reference(ctx, last[-1])
        shown = _show(ctx, capsys)
        assert shown["reference_epoch_id"] == last[-1] and shown["proposed_reference"] is None
    finally:
        ctx.close()
