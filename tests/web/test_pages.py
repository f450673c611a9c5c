"""The pages and their data: map layers in the metric frame, series with thresholds, history, stations, epochs."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from httpx import Client
from PIL import Image

from server.web.mapview import OVERLAY_MAX_PX
from tests.web.sitedata import STEP_M, Site, age_station, make_site


def test_map_document_places_layers_arrows_and_points_in_the_frame(site: Site, viewer: Client) -> None:
    """Bounds come from the GeoTIFF transform; arrows keep the product's displacement; levels follow the rules."""
    e = site.epoch_ids[-1]
    doc = viewer.get(f"/web/data/map/{e}.json").json()
    names = [layer["name"] for layer in doc["layers"]]
    assert names == ["background", "difference", "displacement", "mask", "precision"]
    rows, cols = 160, 240
    for layer in doc["layers"]:
        assert layer["bounds"] == [[0.0, 0.0], [rows * 0.5, cols * 0.5]]
    shift = STEP_M * 4
    mags = np.array([v[4] for v in doc["vectors"]])
    assert doc["vector_count"] == len(doc["vectors"]) == 81
    assert abs(mags.max() - shift) < 1e-3  # the lobe centre moved by the epoch's shift
    centre = next(v for v in doc["vectors"] if v[0] == 60.0 and v[1] == 40.0)
    assert centre[5] == "alert"  # 0.16 m: over alert (0.10), under alarm (0.30)
    assert abs(centre[2] - 60.0 - 0.6 * shift) < 1e-3 and abs(centre[3] - 40.0 + 0.8 * shift) < 1e-3
    p1 = next(p for p in doc["points"] if p["id"] == "p1")
    assert (p1["x"], p1["y"], p1["level"]) == (0.0, 0.0, "alert")
    assert abs(p1["displacement_m"] - shift) < 1e-9
    assert doc["figures"]["stable_rms_m"] == 0.0172 and doc["figures"]["stable_nmad_m"] == 0.014


def test_map_page_shows_legends_figures_and_a_text_alternative(site: Site, viewer: Client) -> None:
    """Legend with colour map name and range, scale of arrows, stable-ground figures, the points table."""
    html = viewer.get("/map").text
    assert 'id="map"' in html and "/static/vendor/leaflet/leaflet.js" in html
    assert "Displacement magnitude" in html and "cividis" in html and "PuOr" in html
    assert "linear-gradient" in html
    assert "0.017 m" in html and "0.014 m" in html  # RMS, NMAD on stable ground
    assert "Virtual points (text alternative of the map)" in html and "series of p1" in html
    assert 'aria-label="Map of epoch' in html


def test_overlays_are_downsampled_pngs_not_the_full_raster(tmp_path: Any) -> None:
    """A 2400 x 1600 product is served at most OVERLAY_MAX_PX on a side, NaN transparent."""
    from tests.web.conftest import sign_in

    s = make_site(tmp_path, f"sqlite:///{tmp_path / 'big.db'}", epochs=2, shape=(1600, 2400))
    from server.api.app import create_app
    from tests.server.factory import LiveServer

    with LiveServer(create_app(s.ctx)) as live, Client(base_url=live.url, follow_redirects=True) as c:
        sign_in(c, s.viewer)
        r = c.get(f"/web/overlays/{s.epoch_ids[-1]}/difference.png")
        assert r.headers["content-type"] == "image/png"
        image = Image.open(io.BytesIO(r.content))
        assert image.size == (OVERLAY_MAX_PX, round(1600 * OVERLAY_MAX_PX / 2400))
        assert image.mode == "RGBA" and image.getpixel((0, 0))[3] == 0  # the NaN corner
        again = c.get(f"/web/overlays/{s.epoch_ids[-1]}/difference.png",
                      headers={"If-None-Match": r.headers["etag"]})
        assert again.status_code == 304
    s.ctx.close()


def test_series_data_carry_thresholds_and_the_csv_is_the_apis(site: Site, viewer: Client) -> None:
    """Displacement per epoch, velocity per day, the zone rule's thresholds, and the API's CSV columns."""
    doc = viewer.get("/web/data/series/point/p1.json").json()
    (p1,) = doc["points"]
    assert [round(d, 6) for d in p1["displacement_m"]] == [round(STEP_M * i, 6) for i in range(1, 5)]
    # a steady lobe: every epoch carries the robust line's slope (server/pipeline/series.py), with its sigma
    assert all(abs(v - STEP_M * 24) < 1e-9 for v in p1["velocity_m_per_day"])
    assert all(s is not None and s < 1e-6 for s in p1["velocity_sigma_m_per_day"])
    assert p1["thresholds"] == {"displacement": {"attention": 0.05, "alert": 0.10, "alarm": 0.30}}
    zone = viewer.get("/web/data/series/zone/lobe.json").json()
    assert [p["id"] for p in zone["points"]] == ["p1", "p2"]
    csv = viewer.get("/web/series/p1.csv")
    assert csv.headers["content-type"].startswith("text/csv")
    assert csv.text.splitlines()[0].startswith("point_id,zone,epoch_id,t_utc,displacement_m")
    assert len(csv.text.strip().splitlines()) == 5
    assert viewer.get("/series/point/nope").status_code == 404


def test_alert_history_lists_each_transition_with_its_mail(site: Site, viewer: Client) -> None:
    """The engine recorded new (attention) then escalated (alert), each with the e-mail it queued."""
    html = viewer.get("/alerts").text
    history = html[html.index('id="h-history"'):]
    assert history.index("event-escalated") < history.index("event-new")
    assert history.count("queued") == 2
    from sqlalchemy import select

    from server.db.models import AlertEvent

    with site.ctx.sessions() as session:
        events = session.scalars(select(AlertEvent).order_by(AlertEvent.id)).all()
        assert [(e.kind, e.level) for e in events] == [("new", "attention"), ("escalated", "alert")]
        assert all(e.notification_id is not None for e in events)


def test_status_strip_warns_when_a_station_goes_stale(site: Site, app: Any, viewer: Client) -> None:
    """Fresh: no warning; after the station's telemetry ages past its limit, the fragment says so."""
    strip = viewer.get("/web/fragments/status").text
    assert 'data-stale="no"' in strip and "alert</span>" in strip
    age_station(site.ctx, "box-left", hours=8.0)
    app.state.web_fragments.invalidate()
    strip = viewer.get("/web/fragments/status").text
    assert 'data-stale="yes"' in strip
    assert "no telemetry from box-left for more than 2 h" in strip
    assert "no upload from box-left for more than 6 h" in strip
    assert "box-right for more than" not in strip


def test_stations_table_and_series(site: Site, viewer: Client) -> None:
    """Battery, temperatures, signal, clock offset and the last rotation correction with its inliers."""
    html = viewer.get("/stations").text
    assert "12.60 V" in html and "12.0 °C" in html and "0.020 s" in html
    assert "796 inliers" in html  # epoch 5's stabilisation (800 - 4)
    doc = viewer.get("/web/data/stations/box-left.json").json()
    assert len(doc["t"]) == 12 and doc["t"] == sorted(doc["t"])
    assert viewer.get("/web/data/stations/nope.json").status_code == 404


def test_epochs_browse_and_detail(site: Site, viewer: Client) -> None:
    """The day's epochs with states; an epoch's products download through the session."""
    html = viewer.get("/epochs").text
    for e in site.epoch_ids:
        assert f'href="/epochs/{e}"' in html
    e = site.epoch_ids[-1]
    detail = viewer.get(f"/epochs/{e}").text
    assert "change/difference.tif" in detail and "Promote to reference" not in detail
    r = viewer.get(f"/web/products/{e}/change/vectors_relaxation.geojson")
    assert r.status_code == 200 and len(r.json()["features"]) == 81
    assert viewer.get("/epochs?day=2001-01-01").text.count("No epoch on 2001-01-01") == 1


def test_pages_forbid_other_origins(viewer: Client) -> None:
    """Every page carries a Content-Security-Policy limited to this origin."""
    r = viewer.get("/map")
    csp = r.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "script-src 'self'" in csp
    assert r.headers["x-frame-options"] == "DENY"
