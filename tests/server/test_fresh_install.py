"""A fresh install measures: deploy/server/README.md followed literally, with the configuration defaults.

`slopewatch server init --data-dir D --site site.toml` (nothing about stages or plugins), one alert rule
added to server.toml as the operator edits it, two station daemons rendering twin pictures and uploading
over a real OpenSSH sshd (as the demo does), then `server ingest`, `server process`, `server alerts` and
`server status` as cron or the systemd unit would run them. The first good epoch becomes the reference by
itself, the later one is stabilised, measured and compared; its products open georeferenced and the alert
reaches the SMTP sink. Then fogged epochs: each rejected after one attempt, and after N the health alert.
"""

from __future__ import annotations

import contextlib
import email
import io
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from datetime import UTC, datetime, timedelta
from email import policy
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomli_w
from sqlalchemy import select

from server.context import ServerContext
from server.db.models import Alert, Epoch, Job, SeriesValue
from server.demo.mailsink import MailSink
from server.demo.report import epoch_rows
from server.demo.run import SNTP_CHILD, _next_slot, _station_config, _stop
from server.demo.sftp import start_local_sshd
from server.processing.worker import product_dir
from shared import cli as shared_cli
from shared.fsutil import atomic_write_text
from shared.twin.democlock import demo_epoch
from shared.wire import (
    CaptureSidecar,
    ClockState,
    Exposure,
    ImageFile,
    SensorReadings,
    dump_sidecar,
    make_capture_id,
)

SCALE = 0.15  # small twin: the demo runs 0.25
PERIOD_S = 15.0
FOG_EPOCHS = 3  # alerts.health.no_measurement_epochs default


def slopewatch(*args: str) -> tuple[int, str, str]:
    """The console script's main in this process, its output captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = shared_cli.main(list(args))
    return code, out.getvalue(), err.getvalue()


def utc(t: datetime) -> datetime:
    """A database time as an aware UTC time (SQLite returns them naive)."""
    return t if t.tzinfo else t.replace(tzinfo=UTC)


def spawn(argv: list[str], log_path: Path) -> subprocess.Popen[bytes]:
    """A station daemon writing its log to log_path (the parent's handle closed at once)."""
    with log_path.open("ab") as log:
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)


def write_twin(folder: Path) -> None:
    """Two twin epochs (the stations render them on demand), and the site.toml the operator installs."""
    from shared.twin.api import site_toml_text
    from shared.twin.config import scenario_config
    from shared.twin.scene import scene_for

    config = scenario_config("saxe", seed=0, epochs=2, scale=SCALE)
    config.interval_h = PERIOD_S / 3600.0
    folder.mkdir(parents=True)
    atomic_write_text(folder / "twin.json", config.model_dump_json(indent=2) + "\n")
    atomic_write_text(folder / "site.toml", site_toml_text(scene_for(config)))


def fog_upload(ctx: ServerContext, station: str, picture: Path, t: datetime, seq: int) -> None:
    """A fogged copy of a station's picture dropped into its inbox with its sidecar, as the station does."""
    cam = next(c for c in ctx.site.cameras.values() if c.station_id == station)
    image = cv2.imread(str(picture))
    haze = cv2.addWeighted(image, 0.03, np.full_like(image, 205), 0.97, 0.0)
    ok, buf = cv2.imencode(".jpg", haze, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    data = buf.tobytes()
    cid = make_capture_id(station, cam.camera_id, t, seq)
    import hashlib

    doc = CaptureSidecar(
        station_id=station, camera_id=cam.camera_id, captured_at_utc=t, capture_id=cid, monotonic_s=100.0 + seq,
        clock=ClockState(offset_s=0.01, synced=True),
        exposure=Exposure(iso=100, aperture_f=8.0, shutter_s=0.004, focal_length_mm=50.0),
        image=ImageFile(file_name=f"{cid}.jpg", byte_size=len(data), sha256=hashlib.sha256(data).hexdigest(),
                        width_px=cam.width_px, height_px=cam.height_px),
        sensors=SensorReadings(), software_version="test-fog")
    inbox = ctx.paths.station_inbox(station)
    (inbox / f"{cid}.jpg").write_bytes(data)
    (inbox / f"{cid}.jpg.json").write_text(dump_sidecar(doc))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_fresh_install_measures_and_refuses_fog(tmp_path: Path) -> None:
    twin_dir, data = tmp_path / "twin", tmp_path / "srv"
    write_twin(twin_dir)
    children: list[subprocess.Popen[bytes]] = []
    sntp = subprocess.Popen([sys.executable, "-c", SNTP_CHILD], stdout=subprocess.PIPE, start_new_session=True)
    children.append(sntp)
    sshd = None
    ctx: ServerContext | None = None
    try:
        assert sntp.stdout is not None
        sntp_port = int(sntp.stdout.readline().decode().strip())
        with MailSink(tmp_path / "mail") as mail:
            code, out, err = slopewatch("server", "init", "--data-dir", str(data), "--site",
                                        str(twin_dir / "site.toml"), "--recipient", "hazard@example.org",
                                        "--smtp-port", str(mail.port))
            assert code == 0, err
            config = Path(json.loads(out)["config"])
            text = config.read_text()
            assert "stabilise" in text and "plugin_modules = []" in text  # the measuring chain by default
            # the operator's edit (deploy/server/README.md step 5): one displacement rule for the lobe
            doc = tomllib.loads(text)
            doc["alerts"]["rules"] = [{"name": "lobe", "quantity": "displacement", "zone": "lobe-1",
                                       "attention": 0.1, "alert": 0.3, "alarm": 5.0, "confirm_epochs": 1}]
            config.write_text(tomli_w.dumps(doc))
            ctx = ServerContext.open(config)
            assert ctx.config.processing.stages == ["verify", "stabilise", "surface", "change"]
            stations = sorted({c.station_id for c in ctx.site.cameras.values()})
            sshd, how = start_local_sshd(tmp_path / "sshd", ctx.paths.station_inbox(stations[0]))
            if sshd is None:
                if os.environ.get("CI") == "true":
                    pytest.fail(f"the real OpenSSH sshd is required in CI: {how}")
                pytest.skip(f"no OpenSSH sshd here: {how}")
            zero = _next_slot(PERIOD_S, datetime.now(UTC) + timedelta(seconds=6))
            for key in sorted(ctx.site.cameras):
                station = ctx.site.cameras[key].station_id
                cfg = _station_config(tmp_path, key, sshd.transport(ctx.paths.station_inbox(station)), twin_dir,
                                      PERIOD_S, zero, sntp_port)
                children.append(spawn([sys.executable, "-m", "shared.cli", "station", "run", "--config",
                                        str(cfg)], tmp_path / f"station-{key}.log"))
            deadline = time.monotonic() + 6 + 4 * PERIOD_S + 60
            moved: list[int] = []  # complete epochs showing the twin's later epoch (a slot before zero shows 0)
            while time.monotonic() < deadline and not moved:
                assert slopewatch("server", "ingest", "--config", str(config))[0] == 0
                with ctx.sessions() as s:
                    moved = [e.id for e in s.scalars(select(Epoch).where(Epoch.complete.is_(True))).all()
                             if demo_epoch(utc(e.t_utc), PERIOD_S, 2, zero) == 1]
                time.sleep(2.0)
            for proc in children[1:]:
                _stop(proc)
            logs = "".join(p.read_text()[-1500:] for p in tmp_path.glob("station-*.log"))
            assert moved, logs
            assert slopewatch("server", "process", "--config", str(config))[0] == 0
            code, _, err = slopewatch("server", "alerts", "--config", str(config))
            assert code == 0, err

            with ctx.sessions() as s:
                epochs = s.scalars(select(Epoch).where(Epoch.complete.is_(True)).order_by(Epoch.t_utc)).all()
                first, later = epochs[0], next(e for e in epochs if e.id == moved[0])
                assert {e.state for e in epochs} == {"done"}, [(e.state, e.reason) for e in epochs]
                assert first.is_reference and (first.qc or {}).get("reference_chosen") == "automatic"
                series = s.scalars(select(SeriesValue).where(SeriesValue.epoch_id == later.id)).all()
                assert {v.point_id for v in series} >= {vp.id for vp in ctx.site.virtual_points if vp.zone}
            code, out, _ = slopewatch("server", "status", "--config", str(config))
            status = json.loads(out)["comparison"]
            assert status["reference"]["epoch_id"] == first.id and status["reference"]["chosen"] == "automatic"
            assert status["compared_epochs"] >= 1

            change = product_dir(ctx, later.id) / "change"
            import rasterio

            for name in ("difference_map.tif", "displacement_map.tif", "change_mask_map.tif"):
                with rasterio.open(change / name) as ds:
                    assert ds.crs is not None and ds.crs.to_epsg() == ctx.site.crs_epsg, name
                    vps = np.array([[vp.x_m, vp.y_m] for vp in ctx.site.virtual_points])
                    left, bottom, right, top = ds.bounds
                    inside = (vps[:, 0] > left) & (vps[:, 0] < right) & (vps[:, 1] > bottom) & (vps[:, 1] < top)
                    assert inside.all(), (name, ds.bounds)  # on the ground where the site's points are
            gj = json.loads((change / "vectors_relaxation.geojson").read_text())
            assert gj["crs"]["properties"]["name"].endswith(f"EPSG::{ctx.site.crs_epsg}") and gj["features"]

            rows = {r.epoch_id: r for r in epoch_rows(ctx, twin_dir, zero, PERIOD_S)}
            points = rows[later.id].points
            assert sum(p.true_m > 0.3 for p in points) >= 3, points
            for p in points:  # the lobe's movement within the demo test's tolerance
                if p.true_m > 0.3:
                    assert abs(p.measured_m - p.true_m) < 0.03 + 0.05 * p.true_m, p
                else:  # stable ground at 0.15 scale (1/6 of the demo's pixels): a few centimetres
                    assert abs(p.measured_m - p.true_m) < 0.08, p
            # by hand, against the server's reference folder: `pipeline epoch` measures what the queue measured
            hand = tmp_path / "hand"
            later_pics = json.loads((product_dir(ctx, later.id) / "epoch.json").read_text())["pictures"]
            left, right = ((product_dir(ctx, later.id) / later_pics[k]).resolve() for k in ("left", "right"))
            code, out, err = slopewatch("pipeline", "epoch", "--site", str(twin_dir / "site.toml"), "--reference-dir",
                                        str(product_dir(ctx, first.id)), "--left", str(left), "--right", str(right),
                                        "--out", str(hand), "--seed", str(later.id), "--json")
            assert code == 0, err
            by_hand = {r["point"]: r["magnitude_m"] for r in json.loads(out)["change"]["virtual_points"]}
            queued = {r["point"]: r["magnitude_m"]
                      for r in json.loads((change / "report.json").read_text())["virtual_points"]}
            assert by_hand.keys() == queued.keys()
            assert all(abs(by_hand[k] - queued[k]) < 1e-6 for k in queued), (by_hand, queued)
            mails = sorted((tmp_path / "mail").glob("*.eml"))
            assert mails, "no alert mail reached the sink"
            msg = email.message_from_bytes(mails[0].read_bytes(), policy=policy.default)
            assert "lobe" in str(msg["Subject"]).lower() or "alert" in str(msg["Subject"]).lower()

            # fog: N epochs, each rejected after exactly one attempt, then the health alert
            base = product_dir(ctx, first.id)
            manifest = json.loads((base / "epoch.json").read_text())
            with ctx.sessions() as s:
                last = s.scalars(select(Epoch).order_by(Epoch.t_utc.desc())).first()
                assert last is not None
                last_id, t0 = last.id, utc(last.t_utc) + timedelta(seconds=4)
            # captures after the good ones, not in the future: wait for their times when processing the good
            # ones took less than that (it does since issue #25 made the change stage faster)
            ahead_s = (t0 + timedelta(seconds=4 * FOG_EPOCHS) - datetime.now(UTC)).total_seconds()
            if ahead_s > 0:
                time.sleep(ahead_s + 0.5)
            assert t0 + timedelta(seconds=4 * FOG_EPOCHS) < datetime.now(UTC)
            for i in range(FOG_EPOCHS):
                for key, cam in sorted(ctx.site.cameras.items()):
                    fog_upload(ctx, cam.station_id, (base / manifest["pictures"][key]).resolve(),
                               t0 + timedelta(seconds=4 * i + (0.2 if key == "right" else 0.0)), 100 + i)
            assert slopewatch("server", "ingest", "--config", str(config))[0] == 0
            assert slopewatch("server", "process", "--config", str(config))[0] == 0
            assert slopewatch("server", "process", "--config", str(config))[0] == 0  # nothing to retry
            assert slopewatch("server", "alerts", "--config", str(config))[0] == 0
            with ctx.sessions() as s:
                fogged = s.scalars(select(Epoch).where(Epoch.id > last_id).order_by(Epoch.t_utc)).all()
                assert [e.state for e in fogged] == ["rejected"] * FOG_EPOCHS, [(e.state, e.reason) for e in fogged]
                for e in fogged:
                    assert "fog" in (e.reason or "") and (e.qc or {}).get("cause") == "low_texture", e.reason
                    job = s.scalar(select(Job).where(Job.epoch_id == e.id))
                    assert job is not None and job.attempts == 1 and job.state == "done"
                alert = s.scalar(select(Alert).where(Alert.key == f"no_measurement/{ctx.site.site_id}"))
                assert alert is not None and alert.active
    finally:
        if ctx is not None:
            ctx.close()
        if sntp.stdout is not None:
            sntp.stdout.close()
        if sshd is not None:
            sshd.stop()
        for proc in children:
            _stop(proc, grace_s=5.0)
        shutil.rmtree(tmp_path / "sshd", ignore_errors=True)
