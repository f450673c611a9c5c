"""compare_with_reference's cache beside the reference: the site polygons' cells read back, the same products."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.epoch.change import SITE_MASKS_FILE, SurfaceSide, compare_with_reference
from server.pipeline.site_masks import polygon_masks
from shared.config import load_config
from shared.config.site import SiteConfig
from tests.pipeline.test_change_cmd import _generator


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    gen = _generator()
    root = tmp_path_factory.mktemp("twin")
    window = gen.Window(u0_m=44.0, v0_m=-5.0, width_m=46.0, height_m=30.0, cell_m=0.5)
    info: dict[str, Any] = gen.make_twin_surfaces(root, epochs=2, window=window,
                                                   offsets_m={1: (0.06, -0.04, 0.03)})
    return info


def _digests(folder: Path) -> dict[str, str]:
    """SHA-256 of every product but the report (which holds timings and paths)."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
            if p.is_file() and p.name != "report.json"}


def _compare(twin: dict[str, Any], site: SiteConfig, out: Path, cache: Path | None) -> Any:
    return compare_with_reference(site, SurfaceSide(Path(twin["epochs"][0])), SurfaceSide(Path(twin["epochs"][1])),
                                  out, epoch_time_utc="2026-06-01T12:00:00Z", cache_dir=cache)


def test_site_masks_are_read_back_and_give_the_same_products(twin: dict[str, Any], tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    site = load_config(twin["site"], SiteConfig)
    cache = tmp_path / "cache"
    plain = _compare(twin, site, tmp_path / "plain", None)
    first = _compare(twin, site, tmp_path / "first", cache)
    assert (cache / SITE_MASKS_FILE).is_file()
    calls: list[int] = []

    def counting(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return polygon_masks(*args, **kwargs)

    monkeypatch.setattr("server.epoch.change.polygon_masks", counting)
    second = _compare(twin, site, tmp_path / "second", cache)
    assert calls == []  # read from the cache, not projected again
    assert _digests(tmp_path / "plain") == _digests(tmp_path / "first") == _digests(tmp_path / "second")
    for res in (first, second):
        assert res.report["grid"]["stable_cells"] == plain.report["grid"]["stable_cells"]
        assert res.report["change_mask"] == plain.report["change_mask"]
    # other stable polygons: another key, computed again (and fewer stable cells)
    doc = site.model_dump(mode="json", exclude_none=True)
    poly = doc["stable_areas"][0]
    verts = np.asarray(poly["vertices_px"], float)
    centre = verts.mean(axis=0)
    poly["vertices_px"] = (centre + 0.9 * (verts - centre)).tolist()
    smaller = SiteConfig.model_validate(doc)
    third = _compare(twin, smaller, tmp_path / "third", cache)
    assert calls == [1]
    assert third.report["grid"]["stable_cells"] < plain.report["grid"]["stable_cells"]


def test_an_unreadable_cache_is_recomputed(twin: dict[str, Any], tmp_path: Path) -> None:
    site = load_config(twin["site"], SiteConfig)
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / SITE_MASKS_FILE).write_bytes(b"not a zip file")
    _compare(twin, site, tmp_path / "plain", None)
    _compare(twin, site, tmp_path / "cached", cache)
    assert _digests(tmp_path / "plain") == _digests(tmp_path / "cached")
    assert (cache / SITE_MASKS_FILE).read_bytes()[:2] == b"PK"  # rewritten as a valid file
