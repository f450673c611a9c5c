"""One mapping of pipeline errors to 'rejected' (the data said no) or 'retry' (a transient fault): one case each."""

from __future__ import annotations

import errno
from datetime import timedelta
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from sqlalchemy import select
from sqlalchemy.exc import OperationalError

from server.epoch.folder import EpochPictures
from server.epoch.refusals import EpochRefused, classify
from server.processing import photogrammetry
from server.processing.stage_types import EpochContext, StageResult
from server.processing.worker import StageTimeout


def _raised_in_pipeline() -> ValueError:
    """A plain ValueError raised inside a pure pipeline stage (no points to grid)."""
    import numpy as np

    from server.pipeline.map_view import map_grid_for

    try:
        map_grid_for(np.full((3, 2), np.nan), 1.0)
    except ValueError as exc:
        return exc
    raise AssertionError("map_grid_for accepted no points")


def _incomplete_pair() -> EpochRefused:
    try:
        EpochPictures({"left": Path("l.jpg")}).pair("left", "right")
    except EpochRefused as exc:
        return exc
    raise AssertionError("an incomplete pair was accepted")


def _no_reference() -> EpochRefused:
    try:
        photogrammetry.reference_of(SimpleNamespace(reference=None))  # type: ignore[arg-type]
    except EpochRefused as exc:
        return exc
    raise AssertionError("no reference was accepted")


def _pipeline(kind: str, message: str) -> Exception:
    from server.pipeline.icp import IcpError
    from server.pipeline.nuth_kaab import CoregistrationError
    from server.pipeline.rectify import RectifyError
    from server.pipeline.resample import GridMismatchError
    from server.pipeline.stabilise import StabiliseInputError
    from server.pipeline.stereo_surface import SurfaceInputError

    kinds: dict[str, type[Exception]] = {"surface": SurfaceInputError, "stabilise": StabiliseInputError,
                                         "rectify": RectifyError, "coreg": CoregistrationError,
                                         "grid": GridMismatchError, "icp": IcpError}
    return kinds[kind](message)


REJECTED: list[tuple[str, Any, str]] = [
    ("fog: no texture", lambda: _pipeline("surface", "left image has no texture to match (blank, fogged, snow or "
                                                     "night)"), "low_texture"),
    ("low contrast", lambda: _pipeline("surface", "median matching precision 0.25 px exceeds 0.2 px: low contrast "
                                                  "(fog, snow, haze, blur)"), "low_contrast"),
    ("too few matches", lambda: _pipeline("surface", "only 12 feature matches between the rectified images"),
     "too_few_matches"),
    ("too few inliers", lambda: EpochRefused("camera 'left' not stabilised: too few inliers: 3 < 50; low contrast",
                                             "too_few_inliers"), "too_few_inliers"),
    ("poor coverage", lambda: EpochRefused("camera 'left' not stabilised: poor coverage: 4 %", "poor_coverage"),
     "poor_coverage"),
    ("incomplete pair", _incomplete_pair, "incomplete_pair"),
    ("no reference", _no_reference, "no_reference"),
    ("bad stabilisation input", lambda: _pipeline("stabilise", "image and reference differ in size"),
     "stabilise_input"),
    ("no epipolar geometry", lambda: _pipeline("rectify", "baseline is zero"), "geometry"),
    ("co-registration", lambda: _pipeline("coreg", "only 3 overlapping pixels"), "coregistration"),
    ("grids", lambda: _pipeline("grid", "no overlap of the grids"), "grid"),
    ("icp", lambda: _pipeline("icp", "too few voxel points"), "icp"),
    ("pure stage ValueError", _raised_in_pipeline, "pipeline_input"),
]
RETRY: list[tuple[str, Any, str]] = [
    ("disk full", lambda: OSError(errno.ENOSPC, "No space left on device"), "io"),
    ("database outage", lambda: OperationalError("select 1", {}, Exception("connection refused")), "database"),
    ("stage timeout (worker stuck)", lambda: StageTimeout("stage ran longer than 3600 s"), "fault"),
    ("memory", lambda: MemoryError(), "memory"),
    ("connection", lambda: ConnectionResetError("peer reset"), "connection"),
    ("ValueError outside the pipeline", lambda: ValueError("bad state"), "fault"),
]


@pytest.mark.parametrize(("what", "make", "cause"), REJECTED, ids=[r[0] for r in REJECTED])
def test_the_data_saying_no_is_a_rejection(what: str, make: Any, cause: str) -> None:
    outcome = classify(make())
    assert (outcome.verdict, outcome.cause) == ("rejected", cause), what
    assert outcome.reason


@pytest.mark.parametrize(("what", "make", "cause"), RETRY, ids=[r[0] for r in RETRY])
def test_a_transient_fault_is_retried(what: str, make: Any, cause: str) -> None:
    outcome = classify(make())
    assert (outcome.verdict, outcome.cause) == ("retry", cause), what


def fog_stage(ctx: EpochContext) -> StageResult:
    """What the surface stage raises on a fogged pair."""
    raise _pipeline("surface", "left image has no texture to match (blank, fogged, snow or night)")


def test_a_rejected_epoch_ends_after_one_attempt_and_n_raise_the_health_alert(tmp_path: Path) -> None:
    from server.alerts.engine import evaluate
    from server.db.models import Alert, Epoch, Job, StageRun
    from server.ingest.watcher import InboxWatcher
    from server.pairing import pair_pending
    from server.processing.stages import register_stage
    from server.processing.worker import process_available
    from tests.server.factory import T0, make_server, upload_pair

    register_stage("test_fog", fog_stage, replace=True)
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      processing={"stages": ["verify", "test_fog"], "backoff_s": 0.0},
                      alerts={"health": {"no_measurement_epochs": 3}})
    for i in range(3):
        upload_pair(ctx, T0 + timedelta(hours=i), i)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    evaluate(ctx, T0 + timedelta(hours=2, minutes=1))
    assert process_available(ctx) == ["rejected"] * 3
    assert process_available(ctx) == []  # no retry of a refusal
    with ctx.sessions() as s:
        epochs = s.scalars(select(Epoch).order_by(Epoch.id)).all()
        assert [e.state for e in epochs] == ["rejected"] * 3
        assert all(e.reason.startswith("test_fog: left image has no texture") for e in epochs)
        assert all((e.qc or {}).get("cause") == "low_texture" for e in epochs)
        assert [j.attempts for j in s.scalars(select(Job).order_by(Job.epoch_id))] == [1, 1, 1]
        assert len(s.scalars(select(StageRun).where(StageRun.stage == "test_fog")).all()) == 3
        assert s.scalar(select(Epoch).where(Epoch.is_reference.is_(True))) is None
    evaluate(ctx, T0 + timedelta(hours=2, minutes=2))
    with ctx.sessions() as s:
        alert = s.scalar(select(Alert).where(Alert.key == f"no_measurement/{ctx.site.site_id}"))
        assert alert is not None and alert.active, "no health alert after 3 rejected epochs"
    ctx.close()
