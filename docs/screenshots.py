"""Screenshots of every web page from a demo's data, for the README.

    slopewatch demo --out /tmp/demo
    .venv/bin/python docs/screenshots.py /tmp/demo/server/server.toml [--out docs/screenshots]

Serves the data read-only (as `slopewatch server serve` does) on a loopback port, signs in with a fresh admin
token (so the alerts page shows the acknowledge form) and photographs each page in Debian's chromium
(Playwright with executable_path; no browser is downloaded).
"""

from __future__ import annotations

import argparse
import secrets
import socket
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import select  # noqa: E402

from server.api.app import create_app  # noqa: E402
from server.context import ServerContext  # noqa: E402
from server.db.models import Epoch  # noqa: E402
from server.tokens import create_token  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-dev-shm-usage"]


def main() -> int:
    """Take the screenshots."""
    import uvicorn
    from playwright.sync_api import sync_playwright

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("config", type=Path, help="the demo's server.toml")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    writer = ServerContext.open(args.config)
    token = create_token(writer, f"screenshots-{secrets.token_hex(3)}", "admin")
    with writer.sessions() as session:
        newest = session.scalars(select(Epoch).where(Epoch.state == "done").order_by(Epoch.t_utc.desc())).first()
    writer.close()
    ctx = ServerContext.open(args.config, read_only_engine=True)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    server = uvicorn.Server(uvicorn.Config(create_app(ctx), host="127.0.0.1", port=port, log_level="warning",
                                           access_log=False, lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    base = f"http://127.0.0.1:{port}"
    points = [p.id for p in ctx.site.virtual_points]
    pages = [("overview", "/", None), ("map", "/map", '#map[data-ready="yes"]'),
             ("series", f"/series/point/{points[0]}" if points else "/series", '#series[data-ready="yes"]'),
             ("alerts", "/alerts", None), ("stations", "/stations", "#station-charts canvas"),
             ("epochs", "/epochs", None)]
    if newest is not None:
        pages.append(("epoch", f"/epochs/{newest.id}", None))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
            page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
            page.goto(f"{base}/signin")
            page.screenshot(path=str(args.out / "signin.png"))
            page.get_by_label("Token").fill(token)
            page.keyboard.press("Enter")
            page.wait_for_url(f"{base}/")
            for name, url, ready in pages:
                page.goto(base + url)
                if ready:
                    page.wait_for_selector(ready, timeout=30_000)
                page.wait_for_timeout(300)
                page.screenshot(path=str(args.out / f"{name}.png"), full_page=True)
                print(f"{args.out / name}.png  <- {url}")
            browser.close()
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        ctx.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
