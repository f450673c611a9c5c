"""Ingest throughput: complete 21 MP JPEG pairs per minute through the inbox watcher and pairing.

    /work/venv/bin/python bench/server_ingest.py [--pairs 20] [--runs 3] [--width 5616 --height 3744]

Per run: a fresh server, N pairs placed in the two inboxes (not timed), then one timed pass of
InboxWatcher.run_once() + pair_pending() (header checks, sha256, archive copy with fsync, database rows,
receipts, inbox clean-up). Side by side in the same run: the I/O floor (sha256 + fsynced copy of the same
files, nothing else), and the same ingest on PostgreSQL when it is reachable.
Writes bench/reports/server_ingest.{json,md}.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
import uuid
from datetime import timedelta
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

import tests.server.factory as factory  # noqa: E402
from server.ingest.watcher import InboxWatcher  # noqa: E402
from server.pairing import pair_pending  # noqa: E402
from shared.fsutil import sha256_file  # noqa: E402

PG = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def base_jpeg(width: int, height: int, seed: int) -> bytes:
    """A textured full-size JPEG (quality 92), like a DSLR's fine JPEG in size."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, size=(height // 16, width // 16), dtype=np.uint8)
    image = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    image = cv2.add(image, np.asarray(rng.integers(0, 40, size=image.shape, dtype=np.uint8)))
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    return bytes(data.tobytes())


def variant(data: bytes, tag: str) -> bytes:
    """The same picture with a COM segment naming it, so every capture has its own bytes and hash."""
    payload = tag.encode()
    return data[:2] + b"\xff\xfe" + (len(payload) + 2).to_bytes(2, "big") + payload + data[2:]


def place(ctx: Any, pairs: int, images: dict[str, bytes]) -> list[Path]:
    paths = []
    for i in range(pairs):
        for key, station in factory.STATIONS.items():
            t = factory.T0 + timedelta(minutes=i, seconds=0.2 if key == "right" else 0.0)
            up = factory.upload(ctx, station, t, i, data=variant(images[key], f"{station}-{i}"))
            paths.append(up.image)
    return paths


def one_run(url: str, pairs: int, images: dict[str, bytes], tmp: Path) -> float:
    ctx = factory.make_server(tmp, url)
    place(ctx, pairs, images)
    t0 = time.perf_counter()
    report = InboxWatcher(ctx).run_once()
    epochs = pair_pending(ctx)
    elapsed = time.perf_counter() - t0
    assert len(report.stored) == 2 * pairs and len(epochs) == pairs, report.quarantined
    ctx.close()
    return elapsed


def io_floor(pairs: int, images: dict[str, bytes], tmp: Path) -> float:
    src, dst = tmp / "src", tmp / "dst"
    src.mkdir()
    dst.mkdir()
    files = []
    for i in range(pairs):
        for key in images:
            p = src / f"{key}-{i}.jpg"
            p.write_bytes(variant(images[key], f"{key}-{i}"))
            files.append(p)
    t0 = time.perf_counter()
    for p in files:
        sha256_file(p)
        with open(p, "rb") as a, open(dst / p.name, "wb") as b:
            shutil.copyfileobj(a, b, 1 << 20)
            b.flush()
            os.fsync(b.fileno())
    return time.perf_counter() - t0


def pg_url() -> str | None:
    try:
        from sqlalchemy import create_engine, text
        engine = create_engine(PG, connect_args={"connect_timeout": 3})
        schema = f"bench_{uuid.uuid4().hex[:8]}"
        with engine.begin() as conn:
            conn.execute(text(f'CREATE SCHEMA "{schema}"'))
        engine.dispose()
        return f"{PG}?options=-csearch_path%3D{schema}"
    except Exception:  # PostgreSQL is optional for the bench
        return None


def drop_pg(url: str) -> None:
    from sqlalchemy import create_engine, text
    schema = url.rsplit("%3D", 1)[1]
    engine = create_engine(PG)
    with engine.begin() as conn:
        conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
    engine.dispose()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--width", type=int, default=5616)
    parser.add_argument("--height", type=int, default=3744)
    args = parser.parse_args()
    factory.WIDTH, factory.HEIGHT = args.width, args.height
    images = {"left": base_jpeg(args.width, args.height, 1), "right": base_jpeg(args.width, args.height, 2)}
    mb = statistics.mean(len(v) for v in images.values()) / 1e6
    results: dict[str, list[float]] = {"ingest_sqlite_s": [], "ingest_postgres_s": [], "io_floor_s": []}
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="sw-bench-ingest-") as tmp:
            results["ingest_sqlite_s"].append(one_run(f"sqlite:///{tmp}/s.db", args.pairs, images, Path(tmp)))
        with tempfile.TemporaryDirectory(prefix="sw-bench-ingest-") as tmp:
            results["io_floor_s"].append(io_floor(args.pairs, images, Path(tmp)))
        url = pg_url()
        if url is not None:
            try:
                with tempfile.TemporaryDirectory(prefix="sw-bench-ingest-") as tmp:
                    results["ingest_postgres_s"].append(one_run(url, args.pairs, images, Path(tmp)))
            finally:
                drop_pg(url)
        print({k: [round(x, 2) for x in v] for k, v in results.items()}, flush=True)
    summary = {}
    for key, values in results.items():
        if values:
            med = statistics.median(values)
            summary[key.removesuffix("_s")] = {"median_s": med, "pairs_per_min": args.pairs / med * 60.0,
                                              "runs_s": values}
    report = {"benchmark": "server_ingest", "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                                        "python": platform.python_version(),
                                                        "load_avg_1m": os.getloadavg()[0]},
              "inputs": {"pairs": args.pairs, "image_px": [args.width, args.height], "mean_jpeg_mb": round(mb, 2),
                         "sha256_left": hashlib.sha256(images["left"]).hexdigest()},
              "runs": args.runs, "results": summary, "target_pairs_per_min": 50,
              "meets_target": summary["ingest_sqlite"]["pairs_per_min"] >= 50}
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    (out / "server_ingest.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# Ingest throughput", "",
             f"{args.pairs} pairs of {args.width}x{args.height} JPEGs ({mb:.1f} MB each) per run, median of "
             f"{args.runs} runs, {os.cpu_count()} CPUs shared with other work (1-min load {os.getloadavg()[0]:.1f}).",
             "", "| path | median s | pairs/min |", "|---|---|---|"]
    for key, r in summary.items():
        lines.append(f"| {key} | {r['median_s']:.2f} | {r['pairs_per_min']:.0f} |")
    lines += ["", "io_floor = sha256 + fsynced copy of the same files, nothing else (the disk/CPU bound).",
              f"Target >= 50 pairs/min: {'met' if report['meets_target'] else 'NOT met'}."]
    (out / "server_ingest.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
