"""`slopewatch pipeline series`: velocity.csv with the contract's columns from the one estimator, the series
files `change` writes, and bad CSVs refused naming the row and column."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import subprocess
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from server.pipeline.series import kinematics_at
from server.products.series_files import read_series_json
from shared import cli as shared_cli

T0 = datetime(2026, 3, 1, 10, tzinfo=UTC)
HEADER = ("time,point,component,velocity_m_per_day,velocity_sigma_m_per_day,acceleration_m_per_day2,"
          "acceleration_sigma_m_per_day2")


def slopewatch(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the slopewatch console script's main in this process, capturing its output."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = shared_cli.main(list(args))
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def gnss_csv(path: Path) -> dict[str, np.ndarray]:
    """A GNSS-like point in UTM coordinates every 2 days with a fog gap and a 40 cm blunder, and a 2-epoch prism."""
    rng = np.random.default_rng(11)
    days = np.array([d for d in np.arange(0.0, 90.0, 2.0) if not 30.0 <= d < 42.0])
    enu = np.column_stack([412_345.0 + 0.006 * days, 5_123_456.0 - 0.003 * days, 1_650.0 - 0.002 * days])
    obs = enu + rng.normal(0, 0.02, enu.shape)
    obs[10, 1] += 0.40
    lines = ["# exported for the test", "time,point,east,north,up,sigma"]
    for d, (e, n, u) in zip(days, obs, strict=True):
        t = (T0 + timedelta(days=float(d))).isoformat().replace("+00:00", "Z")
        lines.append(f"{t},gnss1,{e:.4f},{n:.4f},{u:.4f},0.02")
    lines += ["2026-03-02T10:00:00+02:00,prism2,1.0,2.0,3.0,0.005", "2026-03-05T10:00:00Z,prism2,1.01,2.0,,0.005"]
    path.write_text("\n".join(lines) + "\n")
    return {"days": days, "obs": np.round(obs, 4)}


def test_series_writes_velocity_csv_and_series_files(tmp_path: Path) -> None:
    truth = gnss_csv(tmp_path / "in.csv")
    out = tmp_path / "out"
    proc = slopewatch("pipeline", "series", "--in", str(tmp_path / "in.csv"), "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert set(report["points"]) == {"gnss1", "prism2"}
    assert report["points"]["gnss1"]["components"]["north"]["gross_errors"] >= 1
    text = (out / "velocity.csv").read_text()
    assert text.splitlines()[0] == HEADER
    rows = list(csv.DictReader(io.StringIO(text)))
    days, obs = truth["days"], truth["obs"]
    assert len(rows) == 3 * (days.size + 2)
    gnss = [r for r in rows if r["point"] == "gnss1"]
    assert [r["component"] for r in gnss[:3]] == ["east", "north", "up"]
    for k, comp, v_true in ((0, "east", 0.006), (1, "north", -0.003), (2, "up", -0.002)):
        mine = [r for r in gnss if r["component"] == comp]
        for i in (3, 20, len(mine) - 1):  # the same estimator as the server's, on displacement from epoch 1
            est = kinematics_at(days, obs[:, k] - obs[0, k], float(days[i]), np.full(days.size, 0.02))
            assert float(mine[i]["velocity_m_per_day"]) == pytest.approx(est.velocity_m_per_day, rel=1e-6)
            assert float(mine[i]["velocity_sigma_m_per_day"]) == pytest.approx(est.velocity_sigma_m_per_day, rel=1e-6)
            assert abs(float(mine[i]["velocity_m_per_day"]) - v_true) < 4 * float(mine[i]["velocity_sigma_m_per_day"])
    prism = [r for r in rows if r["point"] == "prism2"]
    assert prism[0]["time"] == "2026-03-02T08:00:00Z"  # times in UTC
    assert all(r["velocity_m_per_day"] == "" and r["acceleration_sigma_m_per_day2"] == "" for r in prism)
    doc = read_series_json(out / "series.json")
    g = [r for r in doc["rows"] if r["point"] == "gnss1"]
    assert g[0]["dx_m"] == 0.0 and g[10]["gross_error"] is True
    assert abs(g[-1]["dx_m"] - 0.006 * days[-1]) < 0.08
    for name in ("velocity.png", "series.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert (out / "series.csv").read_text().startswith("# slopewatch-series 1\ntime_utc,point,dx_m")
    assert json.loads((out / "report.json").read_text())["format"] == "slopewatch-series-report"


@pytest.mark.parametrize(("text", "message"), [
    ("time,point,east,north\n2026-03-01T00:00:00Z,a,1,2\n", "missing ['up']"),
    ("time,point,east,north,up,sgima\n", "unknown ['sgima']"),
    ("time,point,east,north,up\n2026-03-01T00:00:00Z,a,1,2,3\n2026-03-02T00:00:00Z,a,1,x2,3\n",
     "row 3, column north: 'x2' is not a number"),
    ("time,point,east,north,up\n2026-03-01 10:00,a,1,2,3\n", "row 2, column time: '2026-03-01 10:00' has no time zone"),
    ("time,point,east,north,up\nyesterday,a,1,2,3\n", "row 2, column time: 'yesterday' is not an ISO 8601 time"),
    ("time,point,east,north,up,sigma\n2026-03-01T00:00:00Z,a,1,2,3,-1\n", "row 2, column sigma"),
    ("time,point,east,north,up\n2026-03-01T00:00:00Z,a,1,2,3\n2026-03-01T00:00:00Z,a,1,2,4\n",
     "rows 2 and 3: point 'a' twice"),
    ("time,point,east,north,up\n2026-03-01T00:00:00Z,a,1,2\n", "row 2: 4 cells, the header has 5"),
    ("time,point,east,north,up\n2026-03-01T00:00:00Z,a,,,\n", "row 2: east, north and up are all empty"),
    ("time,point,east,north,up,sigma\n2026-03-01T00:00:00Z,a,1,2,3,0.01\n2026-03-02T00:00:00Z,a,1,2,3,\n",
     "sigma given on some rows only"),
])
def test_bad_csv_is_refused_naming_row_and_column(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "bad.csv").write_text(text)
    proc = slopewatch("pipeline", "series", "--in", str(tmp_path / "bad.csv"), "--out", str(tmp_path / "o"))
    assert proc.returncode != 0
    assert message in proc.stderr and "bad.csv" in proc.stderr, proc.stderr
    assert not (tmp_path / "o").exists()


def test_change_series_uses_the_same_estimator(tmp_path: Path) -> None:
    """`pipeline change --previous` series: kinematics of the raw |dF|, not of the weekly averages."""
    from server.commands.pipeline.change import _write_series
    from server.pipeline.series import estimate_kinematics

    rng = np.random.default_rng(8)
    days = np.array([d for d in range(0, 60, 2) if d not in (20, 22, 24)], dtype=np.float64)
    mags = 0.01 * days + rng.normal(0, 0.02, days.size)
    rows = [{"time_utc": (T0 + timedelta(days=float(d))).isoformat().replace("+00:00", "Z"), "point": "p1",
             "magnitude_m": float(m)} for d, m in zip(days, mags, strict=True)]
    summary = _write_series(tmp_path, rows, "twin")
    doc = json.loads((tmp_path / "virtual_points_series.json").read_text())
    kin = estimate_kinematics(days, mags)
    got = np.array([r["velocity_m_per_day"] for r in doc["rows"]], dtype=np.float64)
    np.testing.assert_allclose(got, kin.velocity, rtol=1e-6)
    np.testing.assert_allclose([r["velocity_sigma_m_per_day"] for r in doc["rows"]], kin.velocity_sigma, rtol=1e-6)
    assert summary["per_point"]["p1"]["latest_velocity_sigma_m_per_day"] == pytest.approx(kin.velocity_sigma[-1])
    assert doc["meta"]["kinematics_window_days"] == 30.0
