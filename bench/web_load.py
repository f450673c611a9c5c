"""Web pages under load: /health, the status strip and every page fragment at 100 concurrent clients, and the
map page's load time in a real browser with full-resolution products.

    .venv/bin/python bench/web_load.py [--duration-s 10] [--runs 3] [--rows 2500 --cols 2000]

The server is uvicorn in its own process, one worker, SQLite, a reader's engine, as `slopewatch server serve`
runs it. Load from `wrk` (apt package wrk) with the session cookie of a signed-in viewer; closed loop (each
client asks again as soon as it has its answer). The map page: Debian's chromium through Playwright, from
navigation to the map drawn with every overlay decoded; the first view after start (overlays made from the
GeoTIFFs) and the median of later views. Writes bench/reports/web_load.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import sys
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_common import repeat, run_wrk, served  # noqa: E402

from tests.web.browser import ARGS, CHROMIUM  # noqa: E402
from tests.web.sitedata import make_site  # noqa: E402

TARGET_P99_MS = 50.0
TARGET_MAP_S = 1.0


def sign_in(base: str, token: str) -> str:
    """The session cookie of a viewer, signed in through the form."""
    import httpx

    with httpx.Client(base_url=base, timeout=30.0) as c:
        form = c.get("/signin").text
        csrf = re.search(r'name="csrf" value="([^"]+)"', form).group(1)  # type: ignore[union-attr]
        r = c.post("/signin", data={"token": token, "csrf": csrf, "next": "/"})
        assert r.status_code == 303, r.text
        return str(c.cookies["sw_session"])


def map_load_s(base: str, cookie: str, views: int) -> tuple[list[float], list[str]]:
    """Seconds from navigation to the map drawn with every overlay decoded, for each view; the URLs it loaded."""
    from playwright.sync_api import sync_playwright

    times = []
    urls: list[str] = []  # the last view's requests
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        for _ in range(views):
            context = browser.new_context(viewport={"width": 1400, "height": 900})  # a fresh cache each view
            context.add_cookies([{"name": "sw_session", "value": cookie, "url": base}])
            page = context.new_page()
            urls.clear()
            page.on("request", lambda r: urls.append(r.url))
            t0 = time.perf_counter()
            page.goto(f"{base}/map")
            page.wait_for_selector('#map[data-ready="yes"]', timeout=60_000)
            page.wait_for_function("() => [...document.querySelectorAll('.leaflet-image-layer')]"
                                   ".every(i => i.complete && i.naturalWidth > 0)", timeout=60_000)
            times.append(time.perf_counter() - t0)
            context.close()
        browser.close()
    return times, urls


def fetch_all_s(urls: list[str], cookie: str) -> float:
    """Seconds for one client to fetch every resource of the page in turn (the server's share of a view)."""
    import httpx

    t0 = time.perf_counter()
    with httpx.Client(cookies={"sw_session": cookie}, timeout=60.0) as c:
        for url in urls:
            c.get(url).raise_for_status()
    return time.perf_counter() - t0


def main() -> int:
    """Run the benchmark and write the report."""
    import httpx

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration-s", type=float, default=10.0)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--rows", type=int, default=2500, help="product grid rows (2500 x 2000 float32 = 20 MB)")
    parser.add_argument("--cols", type=int, default=2000)
    parser.add_argument("--views", type=int, default=6, help="map page loads (the first is cold)")
    args = parser.parse_args()
    if not shutil.which("wrk"):
        raise SystemExit("bench/web_load.py needs wrk (apt-get install wrk)")
    tmp = Path(tempfile.mkdtemp(prefix="sw-bench-web-"))
    site = make_site(tmp, f"sqlite:///{tmp / 'server.db'}", epochs=3, shape=(args.rows, args.cols),
                     web={"refresh_s": 15.0})
    diff = next(site.ctx.paths.products.glob("*/change/difference.tif"))
    raster_mb = diff.stat().st_size / 1e6
    token = site.viewer
    site.ctx.close()
    results: dict[str, Any] = {}
    try:
        with served(tmp / "server.toml") as base:
            cookie = sign_in(base, token)
            views, urls = map_load_s(base, cookie, args.views)
            fetches = [fetch_all_s(urls, cookie) for _ in range(5)]
            results["map_page_load"] = {"first_view_s": views[0],
                                        "later_views_median_s": statistics.median(views[1:]),
                                        "views_s": views, "resources": len(urls),
                                        "server_fetch_all_median_s": statistics.median(fetches)}
            print("map page", {k: v for k, v in results["map_page_load"].items()}, flush=True)
            headers = [f"Cookie: sw_session={cookie}"]
            targets = {"health": (f"{base}/health", []), "status_strip": (f"{base}/web/fragments/status", headers),
                       "alerts_fragment": (f"{base}/web/fragments/alerts", headers),
                       "stations_fragment": (f"{base}/web/fragments/stations", headers)}
            for name, (url, hdrs) in targets.items():
                httpx.get(url, headers=dict(h.split(": ", 1) for h in hdrs), timeout=10).raise_for_status()
                results[name] = repeat(partial(run_wrk, url, hdrs, args.clients, args.duration_s), args.runs, name)
            url, hdrs = targets["status_strip"]
            results["status_strip_10_clients"] = repeat(lambda: run_wrk(url, hdrs, 10, args.duration_s), args.runs,
                                                        "status strip at 10 clients")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    loads = [k for k in results if k != "map_page_load"]
    meets_p99 = all(results[k]["p99_ms"] <= TARGET_P99_MS and results[k]["non_2xx"] == 0 for k in loads
                    if not k.endswith("_10_clients"))
    m = results["map_page_load"]
    meets_map = m["later_views_median_s"] < TARGET_MAP_S
    report = {"benchmark": "web_load", "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                                   "python": platform.python_version()},
              "load_tool": "wrk", "clients": args.clients, "duration_s": args.duration_s, "runs": args.runs,
              "server": "uvicorn, 1 process, SQLite WAL (reader's engine)",
              "products": {"grid": [args.rows, args.cols], "difference_tif_mb": raster_mb},
              "results": results, "load_avg_1m": os.getloadavg()[0],
              "target": {"p99_ms": TARGET_P99_MS, "map_page_load_s": TARGET_MAP_S},
              "meets_target": {"p99": meets_p99, "map_page_load": meets_map}}
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    (out / "web_load.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# Web pages under load", "",
             f"{args.clients} concurrent clients (wrk, signed-in viewer's session cookie), {args.duration_s:g} s per "
             f"run, median of {args.runs} runs, loopback, {os.cpu_count()} CPUs shared with other work (1-min load "
             f"{report['load_avg_1m']:.1f}). Server: {report['server']}; closed loop; the last row is the status "
             "strip at 10 clients (service time without the queue).", "",
             "| endpoint | p50 ms | p90 ms | p99 ms | requests/s | non-2xx |", "|---|---|---|---|---|---|"]
    for name in loads:
        r = results[name]
        lines.append(f"| {name} | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {r['p99_ms']:.1f} | "
                     f"{r['requests_per_s']:.0f} | {r['non_2xx']:.0f} |")
    lines += ["", f"Target p99 <= {TARGET_P99_MS:g} ms for each: {'met' if meets_p99 else 'NOT met'}.", "",
              f"Map page in chromium with full-resolution products ({args.rows} x {args.cols} grid; difference.tif "
              f"{raster_mb:.1f} MB, served as PNG overlays of at most 1024 px): first view after start "
              f"{m['first_view_s']:.2f} s (overlays made from the GeoTIFFs), later views (fresh browser cache each) "
              f"median {m['later_views_median_s']:.2f} s "
              f"({', '.join(f'{v:.2f}' for v in m['views_s'])} s). Target < {TARGET_MAP_S:g} s: "
              f"{'met' if meets_map else 'NOT met'}. The server's share: one client fetching all "
              f"{m['resources']} resources of a view in turn takes {m['server_fetch_all_median_s']:.2f} s (median "
              "of 5); the rest is the browser (parsing, decoding, drawing) on the shared CPUs."]
    (out / "web_load.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
