"""Bench (issue #25): the stabilise and change stages of one later epoch of the full-resolution twin, head vs base.

Quick iterations on the two stages alone: the queue's own stage functions (stabilise_stage, change_stage) on
the EpochContext the worker builds, on a data dir that bench/epoch_chain.py's child mode prepared (reference
epoch 1, later epoch 2 with its surface), each run in a fresh process with the stage modules imported before
the clock starts (their import is timed on its own: a worker process imports them once). Base (a `git
worktree add` of it) and head alternate in one run, --repeats times; medians of wall and CPU time. The change
products of the last run of each are compared file by file (vectors, masks, rasters: bitwise; report.json
without its timings and paths).

Run: .venv/bin/python bench/change_speed.py [--repeats 3] [--base REV] [--profile]
     -> bench/reports/change_speed.{json,md}
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any

from bench_common import base_tree, run_child

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "change_speed"
TWIN = ROOT / "bench" / "out" / "epoch_chain" / "twin"
REPORTS = ROOT / "bench" / "reports"
STAGES = ("stabilise", "change")
EPOCH_ID, REFERENCE_ID = 2, 1


# ---------------------------------------------------------------------------------------------- child side

def run_stages(data: Path, twin: Path, product_dir: Path, profile: Path | None) -> dict[str, Any]:
    """Import the stage modules (timed), then run stabilise and change on the worker's context (timed)."""
    t_imp = time.perf_counter()
    from server.processing.stages import resolve_stage

    fns = {name: resolve_stage(name) for name in STAGES}
    import_s = time.perf_counter() - t_imp
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from epoch_chain import epoch_context, open_data

    ctx = open_data(data, twin)
    epoch = epoch_context(ctx, twin, 1, EPOCH_ID, REFERENCE_ID, product_dir)  # results set per stage
    results: dict[str, Any] = {}
    wall: dict[str, float] = {}
    cpu: dict[str, float] = {}
    profiler = None
    if profile is not None:
        from pyinstrument import Profiler

        profiler = Profiler(interval=0.002)
        profiler.start()
    for name in STAGES:
        ectx = replace(epoch, results=dict(results))
        t0, c0 = time.perf_counter(), time.process_time()
        out = fns[name](ectx)
        wall[name], cpu[name] = time.perf_counter() - t0, time.process_time() - c0
        results[name] = out.qc
    if profiler is not None and profile is not None:
        profiler.stop()
        profile.write_text(profiler.output_text(unicode=False, color=False, show_all=False))
    ctx.close()
    return {"import_s": import_s, "wall_s": wall, "cpu_s": cpu,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "qc": json.loads(json.dumps(results, default=str))}


# --------------------------------------------------------------------------------------------- parent side

def child(tree: Path, *args: str) -> dict[str, Any]:
    """Run this file's child mode with tree's code first on the path; its JSON."""
    return run_child(__file__, tree, "--child", *args)


def prepare(data: Path, label: str) -> Path:
    """A product folder of the later epoch for one commit: the prepared epoch's surface, nothing else."""
    src = data / "products" / f"epoch-{EPOCH_ID:06d}"
    if not (src / "surface" / "surface.json").is_file():
        raise SystemExit(f"{src}: no surface; prepare the data dir with bench/epoch_chain.py's child mode:\n"
                         f"  bench/epoch_chain.py --child {data} {TWIN} 0 1 -\n"
                         f"  bench/epoch_chain.py --child {data} {TWIN} 1 2 1")
    dst = OUT / f"products_{label}" / f"epoch-{EPOCH_ID:06d}"
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    shutil.copytree(src / "surface", dst / "surface")
    return dst


def _report_doc(path: Path) -> Any:
    """report.json without what differs from run to run (timings, creation time, folder paths)."""
    doc = json.loads(path.read_text())
    for key in ("timings_s", "created_utc", "reference", "epoch"):
        doc.pop(key, None)
    vs = doc.get("virtual_points_source") or {}
    for key in ("reference_pictures", "epoch_pictures"):
        vs.pop(key, None)
    return doc


def compare_products(a: Path, b: Path) -> dict[str, Any]:
    """Files of two change folders: which are byte-identical, which differ, which are missing."""
    names = sorted({p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()}
                   | {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()})
    same: list[str] = []
    differ: list[str] = []
    missing: list[str] = []
    for name in names:
        pa, pb = a / name, b / name
        if not (pa.is_file() and pb.is_file()):
            missing.append(name)
        elif name == "report.json":
            (same if _report_doc(pa) == _report_doc(pb) else differ).append(name)
        elif hashlib.sha256(pa.read_bytes()).digest() == hashlib.sha256(pb.read_bytes()).digest():
            same.append(name)
        else:
            differ.append(name)
    return {"same": same, "differ": differ, "missing": missing}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over runs: import, each stage's wall and CPU time, and the change stage's own timings."""
    med = statistics.median
    change_t = [r["qc"]["change"].get("timings_s", {}) for r in runs]
    keys = list(dict.fromkeys(k for t in change_t for k in t))
    stab_t = [r["qc"]["stabilise"].get("timings_s", {}) for r in runs]
    return {"import_median_s": med(r["import_s"] for r in runs),
            "wall_median_s": {s: med(r["wall_s"][s] for r in runs) for s in STAGES},
            "cpu_median_s": {s: med(r["cpu_s"][s] for r in runs) for s in STAGES},
            "total_median_s": med(sum(r["wall_s"].values()) for r in runs),
            "change_timings_median_s": {k: med(t.get(k, float("nan")) for t in change_t) for k in keys},
            "stabilise_timings_median_s": {k: med(t.get(k, float("nan")) for t in stab_t)
                                           for k in dict.fromkeys(k for t in stab_t for k in t)},
            "peak_rss_mb_max": max(r["peak_rss_mb"] for r in runs), "runs": runs}


def markdown(r: dict[str, Any]) -> str:
    """The report as Markdown."""
    b, h = r["base"], r["head"]
    lines = [
        "# Stabilise + change of a later epoch of the full-resolution twin (issue #25)", "",
        f"{r['created_utc']}, {r['machine']['platform']}, {r['machine']['cpus']} CPUs; twin `saxe` seed 7 at "
        "scale 1.0 (5616 x 3744), reference epoch 1 and the later epoch's surface from bench/epoch_chain.py's "
        "child mode; the queue's stabilise_stage and change_stage in a fresh process per run (stage modules "
        f"imported before the clock starts); median of {r['repeats']} runs, base and head alternating.", "",
        f"- base: `{r['commits']['base'][:12]}`", f"- head: `{r['commits']['head'][:12]}`", "",
        "| stage | base wall | head wall | head / base | base CPU | head CPU |", "|---|---|---|---|---|---|"]
    for s in STAGES:
        wb, wh = b["wall_median_s"][s], h["wall_median_s"][s]
        lines.append(f"| {s} | {wb:.2f} | {wh:.2f} | {wh / wb:.2f} | {b['cpu_median_s'][s]:.2f} | "
                     f"{h['cpu_median_s'][s]:.2f} |")
    tb, th = b["total_median_s"], h["total_median_s"]
    lines.append(f"| **stabilise + change** | **{tb:.2f}** | **{th:.2f}** | **{th / tb:.2f}** | "
                 f"{sum(b['cpu_median_s'].values()):.2f} | {sum(h['cpu_median_s'].values()):.2f} |")
    lines.append(f"| import of the stage modules (once per process, not in the above) | {b['import_median_s']:.2f} "
                 f"| {h['import_median_s']:.2f} | | | |")
    lines += ["", "Each run (s, stabilise + change): " + "; ".join(
        f"{label} " + ", ".join(f"{sum(run['wall_s'].values()):.2f}" for run in r[label]["runs"])
        for label in ("base", "head")), "", "## The change stage's own timings (median s)", "",
        "| step | base | head |", "|---|---|---|"]
    ct_b, ct_h = b["change_timings_median_s"], h["change_timings_median_s"]
    for k in dict.fromkeys([*ct_b, *ct_h]):
        lines.append(f"| {k} | {ct_b.get(k, float('nan')):.3f} | {ct_h.get(k, float('nan')):.3f} |")
    st_b, st_h = b["stabilise_timings_median_s"], h["stabilise_timings_median_s"]
    lines += ["", "The stabilise stage's own timings (median s): " + "; ".join(
        f"{label} " + json.dumps({k: round(v, 3) for k, v in t.items()}) for label, t in (("base", st_b),
                                                                                        ("head", st_h)))]
    cmp_ = r["exactness"]
    lines += ["", "## Exactness (change folders of the last run of each)", "",
              f"- byte-identical: {len(cmp_['same'])} files ({', '.join(cmp_['same'])})",
              f"- differing: {', '.join(cmp_['differ']) or 'none'}",
              f"- in one only: {', '.join(cmp_['missing']) or 'none'}",
              f"- stabilised/site.toml identical: {r['stabilised_same']}"]
    return "\n".join(lines) + "\n"


def main() -> int:
    """Alternate base and head over the prepared data dir and write the report."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--base", default="fb6d53d")
    ap.add_argument("--data", type=Path, default=OUT / "data")
    ap.add_argument("--twin", type=Path, default=TWIN)
    ap.add_argument("--profile", action="store_true", help="one head run under pyinstrument, no report")
    ap.add_argument("--only", choices=("base", "head"), help="run one commit only (no report)")
    ap.add_argument("--child", nargs=4, metavar=("DATA", "TWIN", "PRODUCT_DIR", "PROFILE"))
    a = ap.parse_args()
    if a.child:
        data, twin, pdir, prof = a.child
        print(json.dumps(run_stages(Path(data), Path(twin), Path(pdir), None if prof == "-" else Path(prof))))
        return 0
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "server", "shared"],
                                cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip())
    btree, bsha = base_tree(a.base)
    trees = {"base": btree, "head": ROOT}
    if a.profile:
        pdir = prepare(a.data, "head")
        prof = OUT / "profile_head.txt"
        res = child(ROOT, str(a.data), str(a.twin), str(pdir), str(prof))
        print(json.dumps({k: res[k] for k in ("import_s", "wall_s", "cpu_s")}), "->", prof)
        return 0
    if a.only:
        trees = {a.only: trees[a.only]}
    runs: dict[str, list[dict[str, Any]]] = {label: [] for label in trees}
    for rep in range(a.repeats):
        for label, tree in trees.items():
            pdir = prepare(a.data, label)
            res = child(tree, str(a.data), str(a.twin), str(pdir), "-")
            runs[label].append(res)
            print(f"{label} run {rep + 1}: import {res['import_s']:.2f} s, "
                  + ", ".join(f"{s} {res['wall_s'][s]:.2f} s (CPU {res['cpu_s'][s]:.2f})" for s in STAGES)
                  + f"; change {res['qc']['change'].get('timings_s')}", flush=True)
    if a.only:
        return 0
    folders = {label: OUT / f"products_{label}" / f"epoch-{EPOCH_ID:06d}" for label in trees}
    rep_doc = {
        "bench": "change_speed", "created_utc": datetime.now().astimezone().strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_1min_end": os.getloadavg()[0]},
        "inputs": {"data": str(a.data), "twin": str(a.twin), "epoch_id": EPOCH_ID, "reference_id": REFERENCE_ID},
        "repeats": a.repeats, "commits": {"base": bsha, "head": head + ("+uncommitted" if dirty else "")},
        "exactness": compare_products(folders["base"] / "change", folders["head"] / "change"),
        "stabilised_same": (folders["base"] / "stabilised" / "site.toml").read_bytes()
        == (folders["head"] / "stabilised" / "site.toml").read_bytes(),
        "base": summarise(runs["base"]), "head": summarise(runs["head"])}
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / "change_speed.json").write_text(json.dumps(rep_doc, indent=2, default=str) + "\n")
    (REPORTS / "change_speed.md").write_text(markdown(rep_doc))
    print(markdown(rep_doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
