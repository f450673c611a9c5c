"""The server's surface stage passes the configured point spacing to `pipeline surface`."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from server.processing import photogrammetry
from shared.config.server import ProcessingSection


def test_point_spacing_reaches_the_surface_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[list[str]] = []

    def fake_run(module: object, argv: list[str]) -> None:
        seen.append(argv)
        out = Path(argv[argv.index("--out") + 1])
        out.mkdir(parents=True)
        (out / "report.json").write_text(json.dumps({"points": 1, "coverage": 1.0, "timings_s": {}}))

    monkeypatch.setattr(photogrammetry, "_run_command", fake_run)
    pic = SimpleNamespace(path=tmp_path / "x.jpg")
    ctx = SimpleNamespace(captures={"left": pic, "right": pic}, product_dir=tmp_path / "p", reference=None,
                          epoch_id=1, config=SimpleNamespace(site_file=str(tmp_path / "site.toml"),
                                                             processing=ProcessingSection(point_spacing_px=2)))
    photogrammetry.surface_stage(ctx)  # type: ignore[arg-type]
    argv = seen[0]
    assert argv[argv.index("--grid-step-px") + 1] == "2"
    assert ProcessingSection().point_spacing_px == 1
    with pytest.raises(ValueError, match="point_spacing_px"):
        ProcessingSection(point_spacing_px=0)
