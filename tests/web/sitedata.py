"""A monitored site for the web tests, benchmark and screenshots: epochs with change products, series, alerts.

The server, database and product files are real (the same writers and ORM the pipeline uses); the numbers
are made: the lobe moves by a known amount per epoch so the pages can be checked against it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from server.alerts.engine import evaluate
from server.context import ServerContext
from server.db.models import Epoch, Product, Stabilisation, Telemetry
from server.db.session import transaction
from server.processing.stages import SeriesOut
from server.series_store import add_series_values
from server.tokens import create_token
from tests.server.factory import make_server

RULES = [{"name": "lobe-displacement", "quantity": "displacement", "zone": "lobe", "attention": 0.05,
          "alert": 0.10, "alarm": 0.30, "confirm_epochs": 1}]
STEP_M = 0.04  # the lobe's displacement per epoch
CELL_M = 0.5


@dataclass
class Site:
    """What a test needs: the context, tokens and the epochs made."""

    ctx: ServerContext
    viewer: str
    operator: str
    epoch_ids: list[int]
    t0: datetime


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _product(ctx: ServerContext, epoch_id: int, name: str, path: Path, kind: str, media: str,
             now: datetime) -> Product:
    return Product(epoch_id=epoch_id, stage=name.split("/")[0], name=name, kind=kind, media_type=media,
                   path=ctx.paths.relative(path), sha256=_sha(path), byte_size=path.stat().st_size, created_at=now)


def write_products(ctx: ServerContext, epoch_id: int, shift_m: float, shape: tuple[int, int],
                   now: datetime) -> list[Product]:
    """Change and surface products of an epoch: the lobe (a disc at x 60 m, y 40 m) moved by shift_m."""
    from server.products.geotiff import write_geotiff
    from server.products.vectors import write_vectors

    rows, cols = shape
    folder = ctx.paths.products / f"epoch_{epoch_id:06d}"
    change, surface = folder / "change", folder / "surface"
    change.mkdir(parents=True, exist_ok=True)
    surface.mkdir(parents=True, exist_ok=True)
    transform = (CELL_M, 0.0, 0.0, 0.0, -CELL_M, rows * CELL_M)  # x from 0, y from rows * cell down to 0
    yy, xx = np.mgrid[0:rows, 0:cols]
    x = (xx + 0.5) * CELL_M
    y = rows * CELL_M - (yy + 0.5) * CELL_M
    r = np.hypot(x - 60.0, y - 40.0)
    lobe = np.clip(1.0 - r / 25.0, 0.0, 1.0)
    rng = np.random.default_rng(epoch_id)
    diff = -shift_m * lobe + rng.normal(0.0, 0.01, shape)
    diff[:5, :5] = np.nan
    write_geotiff(change / "difference.tif", diff, transform, None, tags={"frame": "slope"},
                  band_names=("normal_difference_m",))
    write_geotiff(change / "change_mask.tif", (lobe > 0.2).astype(np.uint8), transform, None, nodata=None,
                  band_names=("changed",))
    mag = shift_m * lobe
    write_geotiff(change / "displacement.tif", np.stack([mag * 0.6, mag * 0.8, mag * 0.0, mag]), transform, None,
                  band_names=("d1_m", "d2_m", "d3_m", "magnitude_m"))
    gx, gy = np.meshgrid(np.arange(40.0, 81.0, 5.0), np.arange(20.0, 61.0, 5.0))
    start = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    w = np.clip(1.0 - np.hypot(start[:, 0] - 60.0, start[:, 1] - 40.0) / 25.0, 0.0, 1.0) * shift_m
    end = start + np.stack([0.6 * w, -0.8 * w, 0.0 * w], axis=1)
    ones = np.ones(len(start))
    write_vectors(change, "vectors_relaxation", start, end, ones, ones, 0.01 * ones, None, meta={"method": "test"})
    report = {"frame": "slope", "stable_after": {"count": 4000, "mean": 0.0002, "median": 0.0001, "nmad": 0.014,
                                                 "rms": 0.0172, "std": 0.017},
              "coregistration": {"method": "nuth_kaab_2011", "shift_m": {"x": 0.012, "y": -0.004, "z": 0.002}},
              "change_mask": {"changed_area_m2": float((lobe > 0.2).sum() * CELL_M ** 2)}}
    (change / "report.json").write_text(json.dumps(report))
    (surface / "surface.json").write_text(json.dumps({"slope_frame": {"origin_m": [0, 0, 0],
                                                                      "axes": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}}))
    ortho = np.stack([np.clip(90 + 60 * np.sin(x / 7.0) + 40 * lobe, 0, 255),
                      np.clip(110 + 50 * np.cos(y / 9.0), 0, 255), np.full(shape, 80.0)])
    write_geotiff(surface / "ortho_slope.tif", ortho.astype(np.uint8), transform, None, nodata=None,
                  band_names=("red", "green", "blue"))
    write_geotiff(surface / "surface_slope.tif", np.stack([y * 0.3, np.ones(shape), 0.01 * np.ones(shape),
                                                           0.01 + 0.02 * x / x.max()]), transform, None,
                  band_names=("height_m", "count", "spread_m", "precision_m"))
    files = [("change/difference.tif", "geotiff", "image/tiff"), ("change/change_mask.tif", "geotiff", "image/tiff"),
             ("change/displacement.tif", "geotiff", "image/tiff"),
             ("change/vectors_relaxation.geojson", "geojson", "application/geo+json"),
             ("surface/surface.json", "json", "application/json"),  # change/report.json: a file, as the stage leaves it
             ("surface/ortho_slope.tif", "geotiff", "image/tiff"),
             ("surface/surface_slope.tif", "geotiff", "image/tiff")]
    return [_product(ctx, epoch_id, name, folder / name, kind, media, now) for name, kind, media in files]


def make_site(tmp: Path, database_url: str, *, epochs: int = 5, shape: tuple[int, int] = (160, 240),
              t0: datetime | None = None, **sections: Any) -> Site:
    """A server with a reference and `epochs - 1` measured epochs an hour apart, series, alerts and telemetry."""
    t0 = t0 or datetime.now(UTC).replace(microsecond=0) - timedelta(hours=epochs)
    web = {"refresh_s": 1.0, **sections.pop("web", {})}
    ctx = make_server(tmp, database_url, alerts={"rules": RULES}, web=web, **sections)
    ids: list[int] = []
    for i in range(epochs):
        t = t0 + timedelta(hours=i)
        with transaction(ctx.sessions) as session:
            e = Epoch(t_utc=t, complete=True, state="done", is_reference=i == 0, created_at=t, processed_at=t,
                      qc={}, alerts_done=i == 0)
            session.add(e)
            session.flush()
            ids.append(e.id)
            if i > 0:
                for p in write_products(ctx, e.id, STEP_M * i, shape, t):
                    session.add(p)
                add_series_values(session, e.id, t, [SeriesOut("p1", STEP_M * i, "lobe"),
                                                     SeriesOut("p2", STEP_M * i * 0.5, "lobe")])
                for key in ("left", "right"):
                    session.add(Stabilisation(epoch_id=e.id, camera_key=key, omega_deg=0.001 * i, phi_deg=-0.002,
                                              kappa_deg=0.0005, inliers=800 - i, residual_rms_px=0.3))
        evaluate(ctx, t + timedelta(minutes=5), health=False)
    now = datetime.now(UTC)
    with transaction(ctx.sessions) as session:
        for station in ("box-left", "box-right"):
            for k in range(12):
                session.add(Telemetry(station_id=station, t_utc=now - timedelta(minutes=10 * k), source="telemetry",
                                      battery_v=12.6 - 0.01 * k, box_temperature_c=12.0 + 0.2 * k,
                                      camera_temperature_c=14.0, humidity_pct=60.0, signal_csq=18,
                                      clock_offset_s=0.02))
    from server.db.models import Station

    with transaction(ctx.sessions) as session:
        for st in session.query(Station).all():
            st.last_capture_at = now - timedelta(minutes=20)
            st.last_telemetry_at = now - timedelta(minutes=1)

    viewer = create_token(ctx, "hazard-manager", "read")
    operator = create_token(ctx, "operator-anna", "admin")
    return Site(ctx, viewer, operator, ids, t0)


def age_station(ctx: ServerContext, station_id: str, hours: float) -> None:
    """Make a station's newest telemetry and picture `hours` old (it goes stale on the pages)."""
    from sqlalchemy import delete

    from server.db.models import Station

    old = datetime.now(UTC) - timedelta(hours=hours)
    with transaction(ctx.sessions) as session:
        session.execute(delete(Telemetry).where(Telemetry.station_id == station_id, Telemetry.t_utc > old))
        st = session.get(Station, station_id)
        assert st is not None
        st.last_telemetry_at = old
        st.last_capture_at = old
