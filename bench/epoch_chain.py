"""Bench (issue #25): one later epoch of the full-resolution twin through the production path, timed per stage.

A fresh data dir (`init_server`, what `slopewatch server init` writes), the twin's epoch 0 processed as the
reference, then its epoch 1 as a later epoch: the queue's own stage functions (`resolve_stage` over the
server.toml's `processing.stages`: verify, stabilise, surface, change) on the EpochContext the worker builds,
each later epoch in a fresh process (its peak RSS is that process's), --repeats times; the stage modules
are imported before the clock starts and their import is timed apart (a worker process imports them once).
The same is run for the base commit (a `git worktree add` of it, PYTHONPATH pointing there) in the same
run, alternating base and head so that both see the same machine load; both commits' change products of
the last run are scored by the same code against the twin's truth (bench/change_twin_stereo.py: recall,
false area, vectors, stable repeatability).

Run: .venv/bin/python bench/epoch_chain.py [--repeats 3] [--base REV] [--twin DIR]
     -> bench/reports/epoch_chain_x1.{json,md}
"""

from __future__ import annotations

import argparse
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
OUT = ROOT / "bench" / "out" / "epoch_chain"
REPORTS = ROOT / "bench" / "reports"
SCENARIO, SEED, SCALE = "saxe", 7, 1.0
TARGET_S, GOAL_S, TARGET_GB = 20.0, 8.0, 3.0


# ---------------------------------------------------------------------------------------------- child side

def _captures(epoch_dir: Path) -> dict[str, Any]:
    """CaptureInfo of the twin epoch's pictures, as the worker builds them from the archive."""
    from server.processing.stage_types import CaptureInfo

    caps = {}
    for key in ("left", "right"):
        pic = epoch_dir / f"{key}.jpg"
        side = json.loads(pic.with_name(pic.name + ".json").read_text())
        t = datetime.fromisoformat(side["captured_at_utc"].replace("Z", "+00:00"))
        caps[key] = CaptureInfo(side.get("capture_id", f"{epoch_dir.name}-{key}"), side.get("station_id", f"box-{key}"),
                                key, pic, t, int(side["image"]["width_px"]), int(side["image"]["height_px"]), side)
    return caps


def open_data(data: Path, twin: Path) -> Any:
    """The ServerContext of the data dir (server.toml written by init_server when missing)."""
    from server.context import ServerContext
    from server.service import init_server

    config = data / "server.toml"
    if not config.exists():
        init_server(data, twin / "site.toml")
    return ServerContext.open(config)


def epoch_context(ctx: Any, twin: Path, twin_epoch: int, epoch_id: int, reference_id: int | None,
                  product_dir: Path | None = None, results: dict[str, Any] | None = None) -> Any:
    """The worker's EpochContext of a twin epoch (twin epoch 0 as the reference epoch reference_id)."""
    from server.processing.stage_types import EpochContext, ReferenceInfo

    caps = _captures(twin / "epochs" / f"{twin_epoch:03d}")
    reference = None
    if reference_id is not None:
        reference = ReferenceInfo(reference_id, _captures(twin / "epochs" / "000"),
                                  ctx.paths.products / f"epoch-{reference_id:06d}", {})
    return EpochContext(epoch_id=epoch_id, t_utc=min(c.captured_at_utc for c in caps.values()), complete=True,
                        captures=caps, site=ctx.site, config=ctx.config,
                        product_dir=product_dir or ctx.paths.products / f"epoch-{epoch_id:06d}",
                        results=dict(results or {}), reference=reference, attempt=1)


def run_epoch(data: Path, twin: Path, twin_epoch: int, epoch_id: int, reference_id: int | None) -> dict[str, Any]:
    """The configured stages of one epoch, timed; the queue's stage functions on the worker's context."""
    from server.processing.stages import resolve_stage

    ctx = open_data(data, twin)
    product_dir = ctx.paths.products / f"epoch-{epoch_id:06d}"
    if product_dir.exists():
        shutil.rmtree(product_dir)
    # the stage modules are imported before the clock starts, and timed apart: a worker process imports them
    # once, on its first job (until #25's third round they were timed inside the first stage that needed them,
    # stabilise: ~1.4 s of its 4.25 s)
    t_imp = time.perf_counter()
    fns = {name: resolve_stage(name) for name in ctx.config.processing.stages}
    import_s = time.perf_counter() - t_imp
    results: dict[str, dict[str, Any]] = {}
    load_before = os.getloadavg()[0]  # the machine is shared: the 1-minute load beside each run
    times: dict[str, float] = {}
    cpu: dict[str, float] = {}  # the process's CPU time (all threads) per stage
    peaks: dict[str, float] = {}  # the process's peak RSS after each stage: the first that raises it set it
    epoch = epoch_context(ctx, twin, twin_epoch, epoch_id, reference_id, product_dir)  # results set per stage
    t_all = time.perf_counter()
    for name in ctx.config.processing.stages:
        ectx = replace(epoch, results=dict(results))
        t0, c0 = time.perf_counter(), time.process_time()
        out = fns[name](ectx)
        times[name] = time.perf_counter() - t0
        cpu[name] = time.process_time() - c0
        peaks[name] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        results[name] = out.qc
    total = time.perf_counter() - t_all
    use = resource.getrusage(resource.RUSAGE_SELF)
    ctx.close()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"stages_s": times, "stages_cpu_s": cpu, "import_s": import_s, "total_s": total, "peak_rss_mb": peak_mb,
            "peak_rss_mb_after": peaks,
            "product_dir": str(product_dir), "load_1min": [load_before, os.getloadavg()[0]],
            "cpu_s": use.ru_utime + use.ru_stime,  # of the whole process (imports and set-up included)
            "qc": json.loads(json.dumps(results, default=str))}


# --------------------------------------------------------------------------------------------- parent side

def child(tree: Path, *args: str) -> dict[str, Any]:
    """Run this file's child mode with tree's code first on the path; its JSON."""
    return run_child(__file__, tree, "--child", *args)


def ensure_twin(twin: Path) -> float:
    """Render the full-resolution twin (epochs 0 and 1) unless twin holds it; seconds spent."""
    if (twin / "epochs" / "001" / "right.jpg").exists():
        return 0.0
    if twin.exists():
        shutil.rmtree(twin)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "shared.cli", "twin", "render", "--out", str(twin), "--epochs", "2",
                    "--seed", str(SEED), "--scenario", SCENARIO, "--scale", str(SCALE)], cwd=ROOT, check=True,
                   capture_output=True)
    return time.perf_counter() - t0


def accuracy(product_dir: Path, reference_dir: Path, twin: Path) -> dict[str, Any]:
    """The change products scored against the twin's truth by change_twin_stereo's code."""
    sys.path.insert(0, str(ROOT / "bench"))
    from change_twin_stereo import detection, vector_truth

    change = product_dir / "change"
    report = json.loads((change / "report.json").read_text())
    sigma = float((report.get("change_mask") or {}).get("sigma_m") or 0.0)
    out: dict[str, Any] = {"stable_after": report.get("stable_after"),
                           "detection": detection(change, reference_dir / "surface", twin, 1, sigma),
                           "vectors": {}}
    for name in ("relaxation", "area", "icp_voxels"):
        if (change / f"vectors_{name}.csv").exists():
            out["vectors"][name] = vector_truth(change, twin / "truth" / "001", name)
    return out


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Median per stage and total, max peak RSS over the runs."""
    stages = list(runs[0]["stages_s"])
    return {"stages_median_s": {s: statistics.median(r["stages_s"][s] for r in runs) for s in stages},
            "total_median_s": statistics.median(r["total_s"] for r in runs),
            "cpu_median_s": statistics.median(r.get("cpu_s", float("nan")) for r in runs),
            "stages_cpu_median_s": {s: statistics.median(r.get("stages_cpu_s", {}).get(s, float("nan")) for r in runs)
                                    for s in stages},
            "import_median_s": statistics.median(r.get("import_s", float("nan")) for r in runs),
            "peak_rss_mb_max": max(r["peak_rss_mb"] for r in runs),
            "runs": runs}


def main() -> int:
    """Run the chain for the base commit and this tree, alternating, and write the report."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--base", default=os.environ.get("EPOCH_CHAIN_BASE", "f86d2ad"),
                    help="the commit to compare with (default: the commit this work started from)")
    ap.add_argument("--twin", type=Path, default=OUT / "twin")
    ap.add_argument("--child", nargs=5, metavar=("DATA", "TWIN", "TWIN_EPOCH", "EPOCH_ID", "REFERENCE_ID"))
    a = ap.parse_args()
    if a.child:
        data, twin, k, eid, ref = a.child
        res = run_epoch(Path(data), Path(twin), int(k), int(eid), None if ref == "-" else int(ref))
        print(json.dumps(res))
        return 0
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "server", "shared",
                                 "station", "bench/*.py"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.strip())  # code only: reports and README do not count
    btree, bsha = base_tree(a.base)
    t_render = ensure_twin(a.twin)
    trees = {"base": btree, "head": ROOT}
    refs: dict[str, dict[str, Any]] = {}
    later: dict[str, list[dict[str, Any]]] = {"base": [], "head": []}
    for label, tree in trees.items():
        data = OUT / f"data_{label}"
        if data.exists():
            shutil.rmtree(data)
        refs[label] = child(tree, str(data), str(a.twin), "0", "1", "-")
        print(f"{label}: reference epoch {refs[label]['total_s']:.1f} s", flush=True)
    for rep in range(a.repeats):
        for label, tree in trees.items():
            data = OUT / f"data_{label}"
            if later[label]:
                shutil.rmtree(later[label][-1]["product_dir"], ignore_errors=True)  # 0.7 GB each: keep the last
            res = child(tree, str(data), str(a.twin), "1", str(2 + rep), "1")
            later[label].append(res)
            print(f"{label} run {rep + 1}: {res['total_s']:.1f} s {res['stages_s']} "
                  f"peak {res['peak_rss_mb']:.0f} MB", flush=True)
    summary = {label: summarise(runs) for label, runs in later.items()}
    for label in trees:
        summary[label]["reference_epoch"] = {k: refs[label][k] for k in ("stages_s", "total_s", "peak_rss_mb")}
        summary[label]["accuracy"] = accuracy(Path(later[label][-1]["product_dir"]),
                                              OUT / f"data_{label}" / "products" / "epoch-000001", a.twin)
    rep_doc = {
        "bench": "epoch_chain", "created_utc": datetime.now().astimezone().strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "inputs": {"twin": str(a.twin), "scenario": SCENARIO, "seed": SEED, "scale": SCALE, "epochs": [0, 1],
                   "render_s": t_render, "repeats": a.repeats},
        "commits": {"base": bsha, "head": head + ("+uncommitted" if dirty else "")},
        "targets": {"wall_s": TARGET_S, "goal_s": GOAL_S, "peak_gb": TARGET_GB},
        "base": summary["base"], "head": summary["head"]}
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / "epoch_chain_x1.json").write_text(json.dumps(rep_doc, indent=2, default=str) + "\n")
    (REPORTS / "epoch_chain_x1.md").write_text(markdown(rep_doc))
    print(markdown(rep_doc))
    return 0


def _acc_rows(acc: dict[str, Any]) -> dict[str, str]:
    """The accuracy figures of one commit as table cells."""
    st = acc.get("stable_after") or {}
    det = acc["detection"]
    cells = {"stable RMS after co-registration": f"{100 * st['rms']:.2f} cm" if "rms" in st else "-",
             "stable NMAD after co-registration": f"{100 * st['nmad']:.2f} cm" if "nmad" in st else "-",
             "recall > 5 cm": f"{100 * det['recall_gt_5cm']:.1f} %",
             "recall 5-10 cm": f"{100 * det['recall_5_to_10cm']:.1f} %",
             "false area on still ground": f"{100 * det['false_area_on_still_ground']:.2f} %"}
    for name, v in acc["vectors"].items():
        b = v.get("0.1-0.5 m") or v.get("all") or {}
        if b:
            cells[f"vectors {name} 0.1-0.5 m: n / RMS 3D / direction"] = (
                f"{b['n']} / {100 * b['rms_3d_m']:.1f} cm / {b['direction_median_deg']:.1f} deg")
    return cells


def _features_state(run: dict[str, Any]) -> str:
    """How one run's stabilisation got the reference picture's features: computed, read (or mixed per camera)."""
    qc = (run.get("qc") or {}).get("stabilise") or {}
    states = {str(v.get("reference_features", "computed")) for v in qc.values() if isinstance(v, dict)
              and "inliers" in v}  # one dict per camera; the base's have no such entry: they compute them
    return "/".join(sorted(states)) if states else "-"


def markdown(r: dict[str, Any]) -> str:
    """The report as Markdown."""
    b, h = r["base"], r["head"]
    lines = [
        "# A later epoch of the full-resolution twin through the production path (issue #25)", "",
        f"{r['created_utc']}, {r['machine']['platform']}, {r['machine']['cpus']} CPUs; "
        f"twin `{r['inputs']['scenario']}` seed {r['inputs']['seed']} at scale {r['inputs']['scale']} (5616 x 3744), "
        "epoch 0 as the reference, epoch 1 as the later epoch. A fresh data dir (`init_server`), "
        "the queue's stage functions from server.toml's "
        f"`processing.stages` on the worker's EpochContext, each later epoch in its own process (the stage modules "
        "imported before the clock starts, timed apart: a worker imports them once); median of "
        f"{r['inputs']['repeats']} runs, base and head alternating in the same run.", "",
        f"- base: `{r['commits']['base'][:12]}` (the commit this work started from, a `git worktree add` of it)",
        f"- head: `{r['commits']['head'][:12]}{'' if '+' not in r['commits']['head'] else ' + uncommitted'}`",
        f"- target: <= {r['targets']['wall_s']:g} s and <= {r['targets']['peak_gb']:g} GB (3000 MB) "
        f"(goal {r['targets']['goal_s']:g} s)",
        "", "## Later epoch, per stage (median s)", "",
        "| stage | base | head | head / base | base CPU | head CPU |", "|---|---|---|---|---|---|"]
    for s, tb in b["stages_median_s"].items():
        th = h["stages_median_s"].get(s, float("nan"))
        cb, ch = b["stages_cpu_median_s"].get(s, float("nan")), h["stages_cpu_median_s"].get(s, float("nan"))
        lines.append(f"| {s} | {tb:.2f} | {th:.2f} | {th / tb if tb else float('nan'):.2f} | {cb:.2f} | {ch:.2f} |")
    lines.append(f"| **total** | **{b['total_median_s']:.1f}** | **{h['total_median_s']:.1f}** | "
                 f"**{h['total_median_s'] / b['total_median_s']:.2f}** |")
    lines.append(f"| import of the stage modules (once per worker process, before the clock) | "
                 f"{b['import_median_s']:.2f} | {h['import_median_s']:.2f} | | | |")
    lines.append(f"| CPU time of the process (user + sys, median; imports included) | {b['cpu_median_s']:.1f} | "
                 f"{h['cpu_median_s']:.1f} | {h['cpu_median_s'] / b['cpu_median_s']:.2f} | | |")
    lines.append(f"| peak RSS (max over runs) | {b['peak_rss_mb_max']:.0f} MB | {h['peak_rss_mb_max']:.0f} MB | "
                 f"{h['peak_rss_mb_max'] / b['peak_rss_mb_max']:.2f} | | |")
    lines += ["", "Each run (s): " + "; ".join(
        f"{label} " + ", ".join(f"{run['total_s']:.1f}" for run in r[label]["runs"])
        for label in ("base", "head")), "",
        "1-minute load average before / after each run (2 cores, shared with other work): " + "; ".join(
            f"{label} " + ", ".join(f"{a:.1f}/{b:.1f}" for a, b in (run["load_1min"] for run in r[label]["runs"]))
            for label in ("base", "head")), "",
        "Peak RSS after each stage (MB, last run; the stage that raises it sets the peak): " + "; ".join(
            f"{label} " + ", ".join(f"{k} {v:.0f}" for k, v in r[label]["runs"][-1]["peak_rss_mb_after"].items())
            for label in ("base", "head")), "",
        "Stabilisation's reference features per run (computed by the first later epoch, read by the next; "
        "the base computes them every time): " + "; ".join(
            f"{label} " + ", ".join(_features_state(run) for run in r[label]["runs"]) for label in ("base", "head")),
        "",
        "Reference epoch (once each, s): " + "; ".join(
            f"{label} {r[label]['reference_epoch']['total_s']:.1f} (" + ", ".join(
                f"{k} {v:.1f}" for k, v in r[label]['reference_epoch']['stages_s'].items()) + ")"
            for label in ("base", "head")), "",
        "## Accuracy of the same runs (last run of each; scored against the twin's truth by change_twin_stereo's code)",
        "", "| figure | base | head |", "|---|---|---|"]
    ab, ah = _acc_rows(b["accuracy"]), _acc_rows(h["accuracy"])
    for key in dict.fromkeys([*ab, *ah]):
        lines.append(f"| {key} | {ab.get(key, '-')} | {ah.get(key, '-')} |")
    for label in ("base", "head"):
        qc = r[label]["runs"][-1]["qc"]
        timings = {s: (qc.get(s) or {}).get("timings_s") for s in qc if (qc.get(s) or {}).get("timings_s")}
        if timings:
            lines += ["", f"The {label}'s per-stage timings as the epoch's QC records them (last run): "
                      + "; ".join(f"{s}: {json.dumps(t)}" for s, t in timings.items())]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
