"""Builders for server tests: a small site, a server data dir, JPEGs and station uploads."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from server.context import ServerContext
from server.db.migrate import upgrade
from shared.config import parse_config
from shared.config.server import ServerConfig
from shared.config.site import SiteConfig
from shared.wire import make_capture_id

WIDTH, HEIGHT = 160, 120
STATIONS = {"left": "box-left", "right": "box-right"}
T0 = datetime(2026, 5, 1, 12, 0, 0, tzinfo=UTC)

SITE_TOML = """\
format_version = 1
site_id = "testslope"
crs_epsg = 2056

[cameras.left]
station_id = "box-left"
width_px = {w}
height_px = {h}
fx_px = 200.0
fy_px = 200.0
cx_px = {cx}
cy_px = {cy}

[cameras.right]
station_id = "box-right"
width_px = {w}
height_px = {h}
fx_px = 200.0
fy_px = 200.0
cx_px = {cx}
cy_px = {cy}

[[virtual_points]]
id = "p1"
zone = "lobe"
x_m = 0.0
y_m = 0.0
z_m = 0.0

[[virtual_points]]
id = "p2"
zone = "lobe"
x_m = 1.0
y_m = 0.0
z_m = 0.0
"""


def site_text(width: int | None = None, height: int | None = None) -> str:
    """The test site.toml (image size WIDTH x HEIGHT unless given)."""
    width, height = width or WIDTH, height or HEIGHT
    return SITE_TOML.format(w=width, h=height, cx=width / 2, cy=height / 2)


def make_jpeg(width: int = WIDTH, height: int = HEIGHT, seed: int = 0, quality: int = 85) -> bytes:
    """A textured JPEG of the given size."""
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 220, size=(height // 8 + 1, width // 8 + 1), dtype=np.uint8)
    image = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return bytes(data.tobytes())


def make_server(tmp: Path, database_url: str, **sections: Any) -> ServerContext:
    """A migrated server with its data dir under tmp; keyword args override server.toml sections."""
    (tmp / "site.toml").write_text(site_text())
    data: dict[str, Any] = {"data_dir": str(tmp / "data"), "database_url": database_url,
                            "site_file": str(tmp / "site.toml")}
    # the factory's pictures are noise at toy size: queue, API and alert tests run the 'verify' stage only
    # unless they name stages (the measuring chain, the default, is tested end to end in test_fresh_install)
    data["processing"] = {"stages": ["verify"]}
    data.update(sections)
    if "stages" not in data["processing"]:
        data["processing"] = {"stages": ["verify"], **data["processing"]}
    config = parse_config(data, ServerConfig, "test server.toml")
    import tomli_w
    (tmp / "server.toml").write_bytes(tomli_w.dumps(config.model_dump(exclude_none=True)).encode())
    site = parse_config(__import__("tomllib").loads(site_text()), SiteConfig, "site.toml")
    ctx = ServerContext(config, site, tmp / "server.toml")
    upgrade(ctx.engine)
    ctx.ensure_layout()
    ctx.sync_stations()
    return ctx


@dataclass
class Upload:
    """What a station put in its inbox."""

    capture_id: str
    image: Path
    sidecar: Path
    sha256: str


def sidecar_doc(station: str, t: datetime, seq: int, data: bytes, name: str, **over: Any) -> dict[str, Any]:
    """A valid sidecar document (a dict) for image bytes; keyword args replace top-level fields."""
    cid = make_capture_id(station, "cam", t, seq)
    doc: dict[str, Any] = {
        "format_version": 1, "station_id": station, "camera_id": "cam", "capture_id": cid,
        "captured_at_utc": t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z",
        "monotonic_s": 1000.0 + seq,
        "clock": {"offset_s": 0.05, "synced": True, "source": "pool.ntp.org"},
        "exposure": {"iso": 100, "aperture_f": 8.0, "shutter_s": 0.004, "focal_length_mm": 50.0},
        "image": {"file_name": name, "byte_size": len(data), "sha256": hashlib.sha256(data).hexdigest(),
                  "width_px": WIDTH, "height_px": HEIGHT, "media_type": "image/jpeg"},
        "sensors": {"battery_v": 12.6, "box_temperature_c": 15.0, "camera_temperature_c": 18.0,
                    "humidity_pct": 40.0},
        "software_version": "test-1",
    }
    doc.update(over)
    return doc


def upload(ctx: ServerContext, station: str, t: datetime, seq: int = 0, data: bytes | None = None,
           name: str | None = None, folder: str | None = None, doc: dict[str, Any] | None = None,
           **over: Any) -> Upload:
    """Put a picture and then its sidecar into a station inbox, as the station does after its renames."""
    data = make_jpeg(seed=seq + (0 if station.endswith("left") else 1000)) if data is None else data
    cid = make_capture_id(station, "cam", t, seq)
    name = name or f"{cid}.jpg"
    inbox = ctx.paths.inbox / folder if folder else ctx.paths.station_inbox(station)
    inbox.mkdir(parents=True, exist_ok=True)
    doc = doc if doc is not None else sidecar_doc(station, t, seq, data, name, **over)
    image = inbox / name
    image.write_bytes(data)
    sidecar = inbox / (name + ".json")
    sidecar.write_text(json.dumps(doc))
    return Upload(str(doc.get("capture_id", cid)), image, sidecar, hashlib.sha256(data).hexdigest())


def upload_pair(ctx: ServerContext, t: datetime, seq: int, dt_s: float = 0.3) -> tuple[Upload, Upload]:
    """A left and a right picture dt_s apart."""
    return (upload(ctx, STATIONS["left"], t, seq),
            upload(ctx, STATIONS["right"], t + timedelta(seconds=dt_s), seq))


def age_files(paths: list[Path], seconds: float) -> None:
    """Make files look older (for stale-upload rules)."""
    for path in paths:
        st = path.stat()
        os.utime(path, (st.st_atime - seconds, st.st_mtime - seconds))


class LiveServer:
    """The API app served by uvicorn on a free loopback port in a thread (a real HTTP peer)."""

    def __init__(self, app: Any) -> None:
        import socket
        import threading

        import uvicorn
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            self.port = int(sock.getsockname()[1])
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    access_log=False, lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        import time
        self.thread.start()
        end = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > end or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
