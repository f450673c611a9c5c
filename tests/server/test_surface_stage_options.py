"""The server's surface stage passes its configured cameras and point spacing to build_surface."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from server.epoch.results import SurfaceResult
from server.processing import photogrammetry
from shared.config.server import PairingSection, ProcessingSection


def test_point_spacing_reaches_build_surface(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[dict[str, Any]] = []

    def fake_build(site: object, left: Path, right: Path, out: Path, options: Any, **kw: Any) -> SurfaceResult:
        seen.append({"left": left, "right": right, "out": out, "options": options, **kw})
        return SurfaceResult(out, 1, {"measured_fraction_of_overlap": 1.0}, {}, {}, {}, [])

    monkeypatch.setattr(photogrammetry, "build_surface", fake_build)
    monkeypatch.setattr(photogrammetry, "write_manifest", lambda *a, **k: None)
    pics = {k: SimpleNamespace(path=tmp_path / f"{k}.jpg") for k in ("left", "right")}
    ctx = SimpleNamespace(captures=pics, product_dir=tmp_path / "p", reference=None, epoch_id=1,
                          t_utc=datetime(2026, 1, 1, tzinfo=UTC), site=SimpleNamespace(site_id="s"), results={},
                          config=SimpleNamespace(processing=ProcessingSection(point_spacing_px=2),
                                                 pairing=PairingSection()))
    result = photogrammetry.surface_stage(ctx)  # type: ignore[arg-type]
    call = seen[0]
    assert call["options"].grid_step_px == 2 and call["reference_surface"] is None and call["replace_out"]
    assert call["options"].cloud_formats == ("ply", "las")  # the text cloud is opt-in
    assert (call["left"], call["right"]) == (tmp_path / "left.jpg", tmp_path / "right.jpg")
    assert call["out"] == tmp_path / "p" / "surface" and result.qc["points"] == 1
    assert ProcessingSection().point_spacing_px == 1
    with pytest.raises(ValueError, match="point_spacing_px"):
        ProcessingSection(point_spacing_px=0)


def test_point_cloud_formats_reach_build_surface_and_bad_ones_are_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[Any] = []

    def fake_build(site: object, left: Path, right: Path, out: Path, options: Any, **kw: Any) -> SurfaceResult:
        seen.append(options)
        return SurfaceResult(out, 1, {"measured_fraction_of_overlap": 1.0}, {}, {}, {}, [])

    monkeypatch.setattr(photogrammetry, "build_surface", fake_build)
    monkeypatch.setattr(photogrammetry, "write_manifest", lambda *a, **k: None)
    pics = {k: SimpleNamespace(path=tmp_path / f"{k}.jpg") for k in ("left", "right")}
    section = ProcessingSection(point_cloud_formats=["txt", "ply", "las"])
    ctx = SimpleNamespace(captures=pics, product_dir=tmp_path / "p", reference=None, epoch_id=1, results={},
                          t_utc=datetime(2026, 1, 1, tzinfo=UTC), site=SimpleNamespace(site_id="s"),
                          config=SimpleNamespace(processing=section, pairing=PairingSection()))
    photogrammetry.surface_stage(ctx)  # type: ignore[arg-type]
    assert seen[0].cloud_formats == ("txt", "ply", "las")
    with pytest.raises(ValueError, match="point_cloud_formats"):
        ProcessingSection(point_cloud_formats=["xyz"])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="point_cloud_formats"):
        ProcessingSection(point_cloud_formats=[])


def test_a_refusal_of_an_unstabilised_epoch_names_the_missing_stabilisation(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 23: the later epoch failed its surface as 'low contrast (fog...)' while its box rotation was
    simply not corrected; without stabilised/site.toml the reason says so."""
    from server.epoch.refusals import classify
    from server.pipeline.stereo_surface import SurfaceInputError

    def foggy(*a: Any, **k: Any) -> SurfaceResult:
        raise SurfaceInputError("median matching precision 0.25 px exceeds 0.2 px: low contrast (fog, snow, haze, "
                                "blur)")

    monkeypatch.setattr(photogrammetry, "build_surface", foggy)
    pics = {k: SimpleNamespace(path=tmp_path / f"{k}.jpg", captured_at_utc=datetime(2026, 1, 1, tzinfo=UTC))
            for k in ("left", "right")}
    ref = SimpleNamespace(epoch_id=1, captures=pics, product_dir=tmp_path / "ref")
    ctx = SimpleNamespace(captures=pics, product_dir=tmp_path / "p", reference=ref, epoch_id=2,
                          t_utc=datetime(2026, 1, 2, tzinfo=UTC), site=SimpleNamespace(site_id="s"),
                          config=SimpleNamespace(processing=ProcessingSection(), pairing=PairingSection()))
    with pytest.raises(Exception) as info:
        photogrammetry.surface_stage(ctx)  # type: ignore[arg-type]
    outcome = classify(info.value)
    assert (outcome.verdict, outcome.cause) == ("rejected", "not_stabilised")
    assert "not stabilised against the reference" in outcome.reason and "box rotation" in outcome.reason
    (tmp_path / "p" / "stabilised").mkdir(parents=True)
    (tmp_path / "p" / "stabilised" / "site.toml").write_text("")
    monkeypatch.setattr(photogrammetry, "epoch_site", lambda ctx: ctx.site)
    with pytest.raises(SurfaceInputError):  # stabilised: the data's own verdict stands (fog)
        photogrammetry.surface_stage(ctx)  # type: ignore[arg-type]
