"""REST API latency under load: GET /api/v1/displacement/latest at 100 concurrent clients on loopback.

    /work/venv/bin/python bench/server_api.py [--duration-s 10] [--runs 3]

Side by side in the same run: the cached /displacement/latest, an uncached epoch detail (database on every
request) and /health. Load from `wrk` (apt package wrk; C, little CPU) when present, else an httpx client.
The server is uvicorn in its own process, one worker, SQLite, as `slopewatch server serve` runs it.
Writes bench/reports/server_api.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from datetime import timedelta
from functools import partial
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_common import repeat, run_wrk, served  # noqa: E402

from server.ingest.watcher import InboxWatcher  # noqa: E402
from server.pairing import pair_pending  # noqa: E402
from server.processing.worker import process_available  # noqa: E402
from server.tokens import create_token  # noqa: E402
from tests.server.factory import T0, make_server, upload_pair  # noqa: E402


def _impl() -> str:
    import importlib.util
    http = "httptools" if importlib.util.find_spec("httptools") else "h11"
    loop = "uvloop" if importlib.util.find_spec("uvloop") else "asyncio"
    return f"{http}, {loop}"


def run_wrk_bearer(url: str, token: str, clients: int, duration_s: float) -> dict[str, float]:
    """One wrk run with the bearer token, two threads."""
    return run_wrk(url, [f"Authorization: Bearer {token}"], clients, duration_s, threads=2)


def run_httpx(url: str, token: str, clients: int, duration_s: float) -> dict[str, float]:
    import asyncio

    import httpx

    async def main() -> list[float]:
        lat: list[float] = []
        end = time.monotonic() + duration_s
        async with httpx.AsyncClient(headers={"Authorization": f"Bearer {token}"},
                                     limits=httpx.Limits(max_connections=clients)) as client:
            async def one() -> None:
                while time.monotonic() < end:
                    t0 = time.perf_counter()
                    (await client.get(url)).raise_for_status()
                    lat.append((time.perf_counter() - t0) * 1000.0)
            await asyncio.gather(*(one() for _ in range(clients)))
        return lat

    lat = sorted(asyncio.run(main()))
    q = statistics.quantiles(lat, n=100)
    return {"p50_ms": q[49], "p90_ms": q[89], "p99_ms": q[98], "requests_per_s": len(lat) / duration_s,
            "non_2xx": 0.0}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration-s", type=float, default=10.0)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--clients", type=int, default=100)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="sw-bench-api-"))
    ctx = make_server(tmp, f"sqlite:///{tmp / 'server.db'}")
    for i in range(20):
        upload_pair(ctx, T0 + timedelta(hours=i), i)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    process_available(ctx)
    token = create_token(ctx, "bench", "read")
    ctx.close()
    tool = "wrk" if shutil.which("wrk") else "httpx"
    runner = run_wrk_bearer if tool == "wrk" else run_httpx
    results: dict[str, Any] = {}
    try:
        import httpx
        with served(tmp / "server.toml") as base:
            targets = {"displacement_latest": f"{base}/api/v1/displacement/latest",
                       "epoch_detail_uncached": f"{base}/api/v1/epochs/10", "health": f"{base}/health"}
            # a dashboard polls a warm server: one request fills the document and token caches
            httpx.get(targets["displacement_latest"], headers={"Authorization": f"Bearer {token}"},
                      timeout=10).raise_for_status()
            for name, url in targets.items():
                results[name] = repeat(partial(runner, url, token, args.clients, args.duration_s), args.runs, name)
            results["displacement_latest_10_clients"] = repeat(
                lambda: runner(targets["displacement_latest"], token, 10, args.duration_s), args.runs,
                "latest at 10 clients")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report = {"benchmark": "server_api", "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                                     "python": platform.python_version()},
              "load_tool": tool, "clients": args.clients, "duration_s": args.duration_s, "runs": args.runs,
              "server": f"uvicorn ({_impl()}), 1 process, SQLite WAL; 20 processed epochs", "results": results,
              "load_avg_1m": os.getloadavg()[0],
              "target": {"displacement_latest_p99_ms": 20.0},
              "meets_target": results["displacement_latest"]["p99_ms"] <= 20.0}
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    (out / "server_api.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# REST API under load", "",
             f"{args.clients} concurrent clients ({tool}), {args.duration_s:g} s per run, median of {args.runs} runs, "
             f"loopback, {os.cpu_count()} CPUs shared with other work (1-min load {report['load_avg_1m']:.1f}). "
             f"Server: {report['server']}. Closed loop: each client asks again as soon as it has its answer; "
             "the last row is the same endpoint at 10 clients (service time without the queue).", "",
             "| endpoint | p50 ms | p90 ms | p99 ms | requests/s | non-2xx |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {r['p99_ms']:.1f} | "
                     f"{r['requests_per_s']:.0f} | {r['non_2xx']:.0f} |")
    lines += ["", f"Target p99 <= 20 ms for displacement/latest: {'met' if report['meets_target'] else 'NOT met'}."]
    (out / "server_api.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
