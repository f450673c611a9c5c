"""REST API: token auth, JSON errors, pagination, products with ETag/Last-Modified, metrics, OpenAPI."""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import httpx
import pytest

from server.api.app import create_app
from server.context import ServerContext
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.stages import EpochContext, ProductOut, SeriesOut, StageResult, register_stage
from server.processing.worker import process_available
from server.tokens import create_token, revoke_token
from shared.fsutil import atomic_write_text
from tests.server.factory import STATIONS, T0, LiveServer, make_server, upload_pair


def api_products(ctx: EpochContext) -> StageResult:
    """Writes a GeoJSON and a series value."""
    ctx.product_dir.mkdir(parents=True, exist_ok=True)
    path = ctx.product_dir / "displacement.geojson"
    atomic_write_text(path, f'{{"type": "FeatureCollection", "features": [], "epoch": {ctx.epoch_id}}}')
    (ctx.product_dir / "change").mkdir(exist_ok=True)
    nested = ctx.product_dir / "change" / "vectors.csv"
    atomic_write_text(nested, "x,y,dx\n0,0,0.01\n")
    return StageResult(products=[ProductOut("displacement.geojson", path, "geojson", {"max_m": 0.01}),
                                 ProductOut("change/vectors.csv", nested, "csv")],
                       series=[SeriesOut("p1", 0.01 * ctx.epoch_id, zone="lobe", dx_m=0.01)])


register_stage("test_api_products", api_products, replace=True)


def _serve(tmp_path: Path, db_url: str) -> Iterator[tuple[ServerContext, httpx.Client, str, str]]:
    ctx = make_server(tmp_path, db_url, processing={"stages": ["verify", "test_api_products"]})
    for i in range(3):
        upload_pair(ctx, T0 + timedelta(hours=i), i)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    process_available(ctx)
    read, admin = create_token(ctx, "hazard", "read"), create_token(ctx, "ops", "admin")
    app = create_app(ctx)
    with LiveServer(app) as live, httpx.Client(base_url=live.url, timeout=10.0) as client:
        client.app = app  # type: ignore[attr-defined]
        yield ctx, client, read, admin
    ctx.close()


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[ServerContext, httpx.Client, str, str]]:
    """The API on SQLite (test_api_on_both_backends covers PostgreSQL)."""
    yield from _serve(tmp_path, f"sqlite:///{tmp_path / 'server.db'}")


def h(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_auth_is_required_and_errors_are_json(served: tuple[ServerContext, httpx.Client, str, str]) -> None:
    ctx, client, read, _ = served
    for path in ("/api/v1/epochs", "/api/v1/displacement/latest", "/api/v1/stations", "/metrics"):
        r = client.get(path)
        assert r.status_code == 401 and r.json()["error"]["reason"].startswith("missing token")
        assert r.headers["www-authenticate"] == "Bearer"
    r = client.get("/api/v1/epochs", headers=h("nonsense"))
    assert r.status_code == 401 and r.json()["error"]["reason"] == "unknown, expired or revoked token"
    assert client.post("/api/v1/epochs/1/reference", headers=h(read)).status_code == 403
    r = client.get("/api/v1/epochs/999", headers=h(read))
    assert r.status_code == 404 and r.json() == {"error": {"status": 404, "reason": "epoch 999 does not exist",
                                                           "detail": None}}
    r = client.get("/api/v1/epochs?limit=0", headers=h(read))
    assert r.status_code == 422 and r.json()["error"]["reason"].startswith("query.limit")
    health = client.get("/health").json()
    assert health["status"] == "ok" and health["reference_epoch_id"] == 1  # the first good epoch, automatically
    epochs = client.get("/api/v1/epochs", headers=h(read)).json()["items"]
    assert [e["id"] for e in epochs if e["is_reference"]] == [1]
    revoke_token(ctx, "hazard")
    client.app.state.tokens = type(client.app.state.tokens)()  # type: ignore[attr-defined]
    assert client.get("/api/v1/epochs", headers=h(read)).status_code == 401


def test_revocation_reaches_a_token_in_steady_use(served: tuple[ServerContext, httpx.Client, str, str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """The fast path re-reads a busy token in the background, so a revoked one is refused within the cache time."""
    import server.api.deps as deps

    ctx, client, read, _ = served
    monkeypatch.setattr(deps, "TOKEN_CACHE_S", 0.4)
    assert client.get("/api/v1/displacement/latest", headers=h(read)).status_code == 200
    revoke_token(ctx, "hazard")
    codes = []
    deadline = time.monotonic() + 1.2
    while time.monotonic() < deadline:
        codes.append(client.get("/api/v1/displacement/latest", headers=h(read)).status_code)
        time.sleep(0.02)
    assert codes[0] == 200  # still cached
    assert codes[-1] == 401 and set(codes) == {200, 401}
    first_refused = codes.index(401)
    assert all(c == 401 for c in codes[first_refused:])  # never accepted again once refused


def test_health_turns_503_when_the_database_goes_and_ok_when_it_is_back(
        served: tuple[ServerContext, httpx.Client, str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    """/health is a snapshot at most HEALTH_MAX_AGE_S old: an outage shows within that, and so does recovery."""
    from sqlalchemy.exc import OperationalError

    import server.api.app as app_module

    _, client, _, _ = served
    assert client.get("/health").json()["database"] == "ok"

    def unreachable(ctx: ServerContext) -> bytes:
        raise OperationalError("select 1", {}, Exception("connection refused"))

    real = app_module.health_body
    monkeypatch.setattr(app_module, "health_body", unreachable)
    deadline = time.monotonic() + app_module.HEALTH_MAX_AGE_S + 2.0
    while (r := client.get("/health")).status_code == 200 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert r.status_code == 503 and r.json()["error"]["reason"] == "database unreachable"
    monkeypatch.setattr(app_module, "health_body", real)
    deadline = time.monotonic() + 3.0
    while (r := client.get("/health")).status_code != 200 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_epochs_paginate_and_link_products(served: tuple[ServerContext, httpx.Client, str, str]) -> None:
    _, client, read, _ = served
    page = client.get("/api/v1/epochs?limit=2", headers=h(read)).json()
    assert page["total"] == 3 and [e["id"] for e in page["items"]] == [3, 2]
    assert page["next"] == "/api/v1/epochs?limit=2&offset=2"
    rest = client.get(page["next"], headers=h(read)).json()
    assert [e["id"] for e in rest["items"]] == [1] and rest["next"] is None
    detail = client.get("/api/v1/epochs/1", headers=h(read)).json()
    assert {c["station_id"] for c in detail["captures"]} == set(STATIONS.values())
    assert [s["stage"] for s in detail["stages"]] == ["verify", "test_api_products"]
    assert all(s["duration_s"] is not None for s in detail["stages"])
    names = {p["name"]: p for p in detail["products"]}
    assert set(names) == {"displacement.geojson", "change/vectors.csv", "preview_left.png", "preview_right.png"}
    nested = client.get(names["change/vectors.csv"]["url"], headers=h(read))
    assert nested.status_code == 200 and nested.text.startswith("x,y,dx")
    assert "text/csv" in nested.headers["content-type"]
    assert client.get("/api/v1/epochs/1/products/change/other.csv", headers=h(read)).status_code == 404
    assert client.get("/api/v1/epochs/1/products/change/.hidden", headers=h(read)).status_code == 422
    r = client.get(names["preview_left.png"]["url"], headers=h(read))
    assert r.status_code == 200 and r.content.startswith(b"\x89PNG")
    assert r.headers["etag"] == f'"{names["preview_left.png"]["sha256"]}"'
    assert r.headers["content-type"] == "image/png"
    again = client.get(names["preview_left.png"]["url"], headers={**h(read), "If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b""
    since = client.get(names["preview_left.png"]["url"],
                       headers={**h(read), "If-Modified-Since": r.headers["last-modified"]})
    assert since.status_code == 304
    stale = client.get(names["preview_left.png"]["url"], headers={**h(read), "If-None-Match": '"other"'})
    assert stale.status_code == 200
    assert client.get("/api/v1/epochs/1/products/nothing.tif", headers=h(read)).status_code == 404


def test_latest_series_stations_alerts(served: tuple[ServerContext, httpx.Client, str, str]) -> None:
    _, client, read, admin = served
    latest = client.get("/api/v1/displacement/latest", headers=h(read)).json()
    assert latest["epoch_id"] == 3 and latest["epoch"] == 3
    assert latest["time"] == latest["t_utc"] == "2026-05-01T14:00:00.150000Z"
    assert set(latest["statistics"]) >= {"displacement.geojson", "points"}
    assert latest["links"]["geojson"] == "/api/v1/epochs/3/products/displacement.geojson"
    assert latest["points"][0]["displacement_m"] == pytest.approx(0.03)
    assert latest["statistics"]["points"]["max_abs_displacement_m"] == pytest.approx(0.03)
    series = client.get("/api/v1/points/p1/series", headers=h(read)).json()
    assert [round(v["displacement_m"], 3) for v in series["values"]] == [0.01, 0.02, 0.03]
    assert series["values"][1]["velocity_m_per_day"] == pytest.approx(0.01 * 24, rel=1e-3)
    assert series["values"][1]["velocity_sigma_m_per_day"] == pytest.approx(0.0, abs=1e-9)  # an exact line
    assert series["values"][1]["acceleration_sigma_m_per_day2"] is None  # 3 epochs: no acceleration, and why
    assert "acceleration" in series["values"][1]["kinematics_note"]
    csv = client.get("/api/v1/points/p1/series?format=csv", headers=h(read))
    assert csv.headers["content-type"].startswith("text/csv") and csv.text.count("\n") == 4
    assert "velocity_sigma_m_per_day,acceleration_sigma_m_per_day2" in csv.text.splitlines()[0]
    assert client.get("/api/v1/points/nope/series", headers=h(read)).status_code == 404
    stations = client.get("/api/v1/stations", headers=h(read)).json()
    assert [s["id"] for s in stations] == sorted(STATIONS.values()) and stations[0]["captures"] == 3
    tele = client.get("/api/v1/stations/box-left/telemetry?limit=2", headers=h(read)).json()
    assert len(tele["items"]) == 2 and tele["items"][0]["battery_v"] == 12.6
    assert client.get("/api/v1/stations/box-left/telemetry?since=2026-05-01T00:00:00",
                      headers=h(read)).status_code == 422
    assert client.get("/api/v1/stations/ghost/telemetry", headers=h(read)).status_code == 404
    assert client.get("/api/v1/alerts", headers=h(read)).json() == {"alerts": [], "notifications": []}
    r = client.post("/api/v1/epochs/2/reference", headers=h(admin))
    assert r.status_code == 200 and r.json() == {"reference_epoch_id": 2, "requeued": []}
    assert client.get("/api/v1/epochs/2", headers=h(read)).json()["is_reference"] is True
    assert client.post("/api/v1/epochs/77/reference", headers=h(admin)).status_code == 404
    assert client.get("/api/v1/quarantine", headers=h(read)).status_code == 403
    assert client.get("/api/v1/quarantine", headers=h(admin)).json() == []
    re = client.post("/api/v1/epochs/3/reprocess", headers=h(admin))
    assert re.status_code == 200 and re.json()["state"] == "queued"


def test_metrics_and_openapi(served: tuple[ServerContext, httpx.Client, str, str]) -> None:
    _, client, read, _ = served
    text = client.get("/metrics", headers=h(read)).text
    assert 'slopewatch_captures_total{station="box-left"} 3' in text
    assert 'slopewatch_epochs{state="done"} 3' in text
    assert "# TYPE slopewatch_last_capture_age_seconds gauge" in text
    assert 'slopewatch_stage_duration_seconds_count{stage="verify"} 3' in text
    schema = client.get("/openapi.json").json()
    for path in ("/api/v1/displacement/latest", "/api/v1/epochs", "/api/v1/epochs/{epoch_id}",
                 "/api/v1/epochs/{epoch_id}/products/{name}", "/api/v1/stations",
                 "/api/v1/stations/{station_id}/telemetry", "/api/v1/points/{point_id}/series", "/api/v1/alerts",
                 "/health", "/metrics"):
        assert path in schema["paths"], path
    assert "HTTPBearer" in schema["components"]["securitySchemes"]


def test_latest_cache_builds_once_and_revalidates_in_the_background() -> None:
    import asyncio

    from server.api.fastpath import LatestCache

    builds: list[int] = []

    def build() -> bytes:
        builds.append(1)
        time.sleep(0.05)
        return f'{{"n": {len(builds)}}}'.encode()

    async def scenario() -> None:
        cache = LatestCache(build, ttl_s=0.2, max_stale_s=5.0)
        assert cache.peek() is None
        entries = await asyncio.gather(*(cache.get() for _ in range(50)))
        assert len(builds) == 1 and {e.body for e in entries} == {b'{"n": 1}'}
        await asyncio.sleep(0.25)
        stale = cache.peek()
        assert stale is not None and stale.body == b'{"n": 1}'  # served stale while rebuilding
        for _ in range(20):
            cache.peek()
        await asyncio.sleep(0.2)
        assert len(builds) == 2 and cache.entry is not None and cache.entry.body == b'{"n": 2}'
        assert cache.entry.etag != entries[0].etag

    asyncio.run(scenario())


def test_latest_follows_new_epochs(served: tuple[ServerContext, httpx.Client, str, str]) -> None:
    ctx, client, read, _ = served
    first = client.get("/api/v1/displacement/latest", headers=h(read))
    assert first.json()["epoch_id"] == 3
    assert client.get("/api/v1/displacement/latest",
                      headers={**h(read), "If-None-Match": first.headers["etag"]}).status_code == 304
    upload_pair(ctx, T0 + timedelta(hours=9), 9)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    assert process_available(ctx) == ["done"]
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        doc = client.get("/api/v1/displacement/latest", headers=h(read)).json()
        if doc["epoch_id"] == 4:
            break
        time.sleep(0.2)
    assert doc["epoch_id"] == 4


def test_api_on_both_backends(tmp_path: Path, db_url: str) -> None:
    for _ctx, client, read, admin in _serve(tmp_path, db_url):
        page = client.get("/api/v1/epochs?limit=2", headers=h(read)).json()
        assert page["total"] == 3 and [e["id"] for e in page["items"]] == [3, 2]
        detail = client.get("/api/v1/epochs/2", headers=h(read)).json()
        product = next(p for p in detail["products"] if p["name"] == "displacement.geojson")
        r = client.get(product["url"], headers=h(read))
        assert r.status_code == 200 and r.headers["etag"] == f'"{product["sha256"]}"'
        assert client.get("/api/v1/displacement/latest", headers=h(read)).json()["epoch_id"] == 3
        assert client.get("/api/v1/points/p1/series", headers=h(read)).json()["values"][2]["displacement_m"] == \
            pytest.approx(0.03)
        assert client.post("/api/v1/epochs/1/reference", headers=h(admin)).status_code == 200
        assert "slopewatch_epochs" in client.get("/metrics", headers=h(read)).text
