"""Bench (issue #25): the SURFACE stage of a later full-resolution twin epoch alone, head against a base commit.

The twin's epoch 0 is processed once as the reference (all stages) and epoch 1 is stabilised against it, by
the base commit's code (the shared set-up; bench/out/surface_speed/data). Each timed run is a fresh process
that calls build_surface, the queue's surface stage, on that stabilised epoch with the server's surface
options (what surface_stage does, without the manifest), with base and head alternating, --repeats times:
wall, CPU (user + sys of the call), peak RSS of the process and the stage's own timings. The last run of
each is compared file by file: the clouds' points, the grids' bands and the mesh, bitwise or by their
largest difference.

Run: .venv/bin/python bench/surface_speed.py [--repeats 3] [--base fb6d53d] [--twin DIR]
     -> bench/reports/surface_speed.{json,md}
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
from pathlib import Path
from typing import Any

import numpy as np
from bench_common import base_tree, run_child

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "surface_speed"
REPORTS = ROOT / "bench" / "reports"
# the full-res twin as bench/epoch_chain.py renders it: this tree's, else the other helper's (read only)
TWIN_CANDIDATES = (ROOT / "bench" / "out" / "epoch_chain" / "twin",
                   ROOT.parent / "speedchg" / "bench" / "out" / "epoch_chain" / "twin")
DEFAULT_BASE = "fb6d53d"
REF_ID, LATER_ID = 1, 2


def _rss_mb() -> float:
    """The process's peak RSS so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class RssSampler:
    """The process's resident set every 20 ms in a thread, to place the peak among the stage's phases."""

    def __init__(self) -> None:
        import threading

        self.samples: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._page_mb = os.sysconf("SC_PAGE_SIZE") / 2.0 ** 20
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with open("/proc/self/statm") as fh:
            while not self._stop.wait(0.02):
                fh.seek(0)
                self.samples.append((time.perf_counter(), int(fh.read().split()[1]) * self._page_mb))

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def per_phase(self, t0: float, timings: dict[str, float]) -> dict[str, float]:
        """Largest sampled RSS (MB) within each phase, the phases taken one after the other from t0."""
        out: dict[str, float] = {}
        start = t0
        for name, dt in timings.items():
            if name in ("total_s", "cloud_write_s"):  # the whole, and the cloud's writing beside the grids
                continue
            inside = [r for t, r in self.samples if start <= t < start + dt]
            out[name] = round(max(inside), 0) if inside else float("nan")
            start += dt
        return out


def _context(data: Path, twin: Path, twin_epoch: int, epoch_id: int, reference_id: int | None) -> Any:
    """The worker's EpochContext of a twin epoch in data (server.toml made by init_server when missing)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from epoch_chain import epoch_context, open_data

    ctx = open_data(data, twin)
    return ctx, epoch_context(ctx, twin, twin_epoch, epoch_id, reference_id)


def setup(data: Path, twin: Path) -> dict[str, Any]:
    """The reference epoch (every configured stage) and the later epoch's stages before surface."""
    from dataclasses import replace

    from server.processing.stages import resolve_stage

    out: dict[str, Any] = {}
    for twin_epoch, epoch_id, ref in ((0, REF_ID, None), (1, LATER_ID, REF_ID)):
        ctx, ectx = _context(data, twin, twin_epoch, epoch_id, ref)
        stages = list(ctx.config.processing.stages)
        if ref is not None:
            stages = stages[:stages.index("surface")]
        results: dict[str, Any] = {}
        for name in stages:
            t0 = time.perf_counter()
            res = resolve_stage(name)(replace(ectx, results=dict(results)))
            results[name] = res.qc
            out[f"epoch {epoch_id} {name}_s"] = time.perf_counter() - t0
        ctx.close()
    return out


def timed_surface(data: Path, twin: Path, out: Path, first: bool = False) -> dict[str, Any]:
    """build_surface of the later epoch into out, as the queue's surface stage calls it: wall, CPU, peak RSS.

    first: the reference epoch's instead (epoch 0, no reference surface: the coarse-to-fine band).
    """
    from server.epoch.surface import build_surface
    from server.processing.photogrammetry import epoch_site, pictures_of, reference_of, surface_options

    ctx, ectx = (_context(data, twin, 0, REF_ID, None) if first else _context(data, twin, 1, LATER_ID, REF_ID))
    options = surface_options(ectx)
    left, right = pictures_of(ectx).pair(options.left_camera, options.right_camera)
    site, ref_surface = epoch_site(ectx), None if first else reference_of(ectx).surface_dir
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rss_before = _rss_mb()
    load = os.getloadavg()[0]
    u0 = resource.getrusage(resource.RUSAGE_SELF)
    with RssSampler() as rss:
        t0 = time.perf_counter()
        result = build_surface(site, left, right, out, options, reference_surface=ref_surface, replace_out=True)
        wall = time.perf_counter() - t0
    u1 = resource.getrusage(resource.RUSAGE_SELF)
    ctx.close()
    return {"wall_s": wall, "cpu_s": (u1.ru_utime - u0.ru_utime) + (u1.ru_stime - u0.ru_stime),
            "sys_s": u1.ru_stime - u0.ru_stime, "minor_faults": u1.ru_minflt - u0.ru_minflt,
            "peak_rss_mb": _rss_mb(), "rss_before_mb": rss_before, "load_1min": [load, os.getloadavg()[0]],
            "timings_s": result.timings_s, "points": result.points, "out": str(out),
            "rss_mb_per_phase": rss.per_phase(t0, result.timings_s)}


# --------------------------------------------------------------------------------------------- parent side

def child(tree: Path, *args: str) -> dict[str, Any]:
    """Run this file's child mode with tree's code first on the path; its JSON."""
    return run_child(__file__, tree, *args)


def find_twin(given: Path | None) -> Path:
    """The rendered full-res twin (epochs 0 and 1): the given folder or the first candidate that holds it."""
    for twin in ([given] if given else list(TWIN_CANDIDATES)):
        if (twin / "epochs" / "001" / "right.jpg").exists():
            return twin
    raise SystemExit(f"no rendered full-res twin in {given or ', '.join(map(str, TWIN_CANDIDATES))}: run "
                     "bench/epoch_chain.py once (it renders bench/out/epoch_chain/twin) or pass --twin")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _max_diff(a: np.ndarray, b: np.ndarray) -> float | None:
    """Largest |a - b| where both are finite; None when the shapes or the NaN patterns differ."""
    if a.shape != b.shape or not np.array_equal(np.isfinite(a), np.isfinite(b)):
        return None
    fin = np.isfinite(a)
    return float(np.max(np.abs(a[fin].astype(np.float64) - b[fin].astype(np.float64)))) if fin.any() else 0.0


def compare(base: Path, head: Path) -> dict[str, Any]:
    """Each product of two surface folders: bitwise equal, else its largest difference per field or band."""
    import rasterio

    from server.products.ply import read_ply

    out: dict[str, Any] = {}
    for f in sorted(p.name for p in base.iterdir()):
        if f == "report.json":
            rb, rh = (json.loads((d / f).read_text()) for d in (base, head))
            out[f] = {"qc_equal": rb["qc"] == rh["qc"], "points_equal": rb["points"] == rh["points"]}
            continue
        hb, hh = base / f, head / f
        if not hh.exists():
            out[f] = {"missing_in_head": True}
            continue
        entry: dict[str, Any] = {"bitwise": _sha(hb) == _sha(hh)}
        if not entry["bitwise"]:
            if f.endswith(".ply"):
                pb, ph = read_ply(hb), read_ply(hh)
                vb, vh = pb.elements["vertex"], ph.elements["vertex"]
                entry["vertices"] = [len(vb), len(vh)]
                if len(vb) == len(vh):
                    entry["max_diff"] = {n: _max_diff(vb[n], vh[n]) for n in vb.dtype.names or ()}
            elif f.endswith(".tif"):
                with rasterio.open(hb) as a, rasterio.open(hh) as b:
                    entry["max_diff"] = [_max_diff(a.read(i), b.read(i)) for i in range(1, a.count + 1)]
            elif f.endswith(".las"):
                import laspy

                la, lb = laspy.read(str(hb)), laspy.read(str(hh))
                entry["points"] = [len(la.points), len(lb.points)]
                # laspy leaves the extra-bytes VLR's deprecated fields uninitialised: the header and the
                # point records are what must agree
                bb, bh = hb.read_bytes(), hh.read_bytes()
                start = la.header.offset_to_point_data
                entry["header_and_points_bitwise"] = bb[:375] == bh[:375] and bb[start:] == bh[start:]
                if len(la.points) == len(lb.points):
                    entry["max_diff"] = {n: _max_diff(np.asarray(la[n]), np.asarray(lb[n]))
                                         for n in ("X", "Y", "Z", "red", "green", "blue", "precision")}
        out[f] = entry
    return out


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians of the runs (wall, CPU, each stage timing) and the largest peak RSS."""
    keys = list(runs[0]["timings_s"])
    return {"wall_median_s": statistics.median(r["wall_s"] for r in runs),
            "cpu_median_s": statistics.median(r["cpu_s"] for r in runs),
            "timings_median_s": {k: statistics.median(r["timings_s"][k] for r in runs) for k in keys},
            "peak_rss_mb_max": max(r["peak_rss_mb"] for r in runs), "runs": runs}


NOTES = """## All A/B runs of this session

Three runs of this bench, 3 pairs each (heads 533a9fe; 6c3a175 adds the parallel picture reads and the mesh
beside the rasters; e68e966 the column-major to_frame; the machine shared with the other helper's epoch benches
at a 1-minute load of 2.5-4.3 on 2 cores, so that the head's threads rarely found a core idle): median of
the 9 runs, wall base 28.1 s, head 22.8 s (0.81); CPU 32.2 / 31.1 s (0.97); match 15.7 / 14.1 s (0.90);
grid + write 7.8 / 7.2 s (0.93); peak RSS 2768-2832 / 2534-2730 MB. The least loaded pair of runs: base
22.1 s, head 17.6 s (0.80). The quiet-machine figure is the lead's bench/epoch_chain.py.

## What the head changes (all of it the same results: see the table above)

- Strips matched two at a time in threads (SurfaceParams.strip_threads = 2): the matcher's single-threaded
  numpy parts (band warp, left-right check, filters) no longer leave a core idle; each strip alone is what it
  was, so the result is the same to the bit (tested). glibc's malloc arenas are capped at 2 for the stage
  (server/pipeline/heap.py): with a fresh arena per matching thread the grids' peak was 3.07 GB, 2.69-2.73 GB
  with the cap (the base: 2.78-2.83 GB).
- The point cloud is written in a thread while the grids are made (surface_from_pair's on_cloud hook); the
  mesh beside the rasters; the stage publishes its folder only once all is complete. `write_s` is now what is
  left after the grids, `cloud_write_s` the cloud's writing beside them.
- LAS and PLY written in chunks of 1 M points (the same bytes; LAS 2.5 M points 0.8 -> 0.45 s alone): the
  writers' buffers are ~0.1 GB, not 0.24 GB, beside the grids.
- The (N, 3) x (3, 3) products of triangulation in blocks of 8192 rows (OpenBLAS runs those on the calling
  thread; a whole strip's started its thread team, which spun beside the matcher: 5.3 % of the stage's CPU
  in perf before, 0.8 % after); the same products to the bit.
- The two pictures decode and the reference reads side by side; to_frame writes a column-major output.

## Tried and not kept

- The least-squares refinement's window solution in place (reused work arrays, the same operations: bitwise
  the same): 3x faster on synthetic data in the main thread, no faster on the twin's strips in the worker
  threads (5.2 s in the solve either way, line profile): its cost is the arithmetic and the 14 filters.
- The side windows' plane and copies only at the pixels that take a side window: 20 % of them do in the first
  iterations, so the gathers cost more (3.6 -> 6.3 ms a call).
- glibc's mmap/trim thresholds raised (MALLOC_MMAP_THRESHOLD_ 32 MB): minor faults -15 %, system time ~-1 s,
  but process-wide and it keeps freed memory resident; not set.
"""


def markdown(r: dict[str, Any]) -> str:
    """The report as Markdown."""
    b, h = r["base"], r["head"]
    lines = ["# The surface stage of a later full-res twin epoch, alone (issue #25)", "",
             f"{r['created_utc']}, {r['machine']['platform']}, {r['machine']['cpus']} CPUs (shared with another "
             f"helper's work: compare the ratios); twin {r['inputs']['twin']} (saxe seed 7, 5616 x 3744), "
             "epoch 0 as the reference, epoch 1 stabilised against it (set up once by the base's code), then "
             "`build_surface` with the server's surface options in a fresh process per run; base and head "
             f"alternating, median of {r['inputs']['repeats']}.", "",
             f"- base: `{r['commits']['base'][:12]}`", f"- head: `{r['commits']['head'][:12]}`", "",
             "| | base | head | head / base |", "|---|---|---|---|"]
    rows = [("**wall (s)**", b["wall_median_s"], h["wall_median_s"]),
            ("CPU of the call (user + sys, s)", b["cpu_median_s"], h["cpu_median_s"])]
    keys = dict.fromkeys([*b["timings_median_s"], *h["timings_median_s"]])
    rows += [(k, b["timings_median_s"].get(k, float("nan")), h["timings_median_s"].get(k, float("nan")))
             for k in keys]
    rows.append(("peak RSS of the process (MB, max)", b["peak_rss_mb_max"], h["peak_rss_mb_max"]))
    for key, name in (("sys_s", "of which system time (s, median)"), ("minor_faults", "minor page faults (median)")):
        if all(key in x for lab in ("base", "head") for x in r[lab]["runs"]):
            rows.append((name, statistics.median(x[key] for x in b["runs"]),
                         statistics.median(x[key] for x in h["runs"])))
    for name, vb, vh in rows:
        lines.append(f"| {name} | {vb:.2f} | {vh:.2f} | {vh / vb if vb else float('nan'):.2f} |")
    lines += ["", "Each run, wall / CPU (s): " + "; ".join(
        f"{lab} " + ", ".join(f"{x['wall_s']:.1f}/{x['cpu_s']:.1f}" for x in r[lab]["runs"])
        for lab in ("base", "head")),
        "", "1-minute load before / after each run: " + "; ".join(
        f"{lab} " + ", ".join(f"{x['load_1min'][0]:.1f}/{x['load_1min'][1]:.1f}" for x in r[lab]["runs"])
        for lab in ("base", "head")),
        "", "Largest RSS sampled in each phase (MB, last run; the cloud is written beside the grids in the head): "
        + "; ".join(f"{lab} " + ", ".join(f"{k.removesuffix('_s')} {v:.0f}"
                                          for k, v in r[lab]["runs"][-1].get("rss_mb_per_phase", {}).items())
                    for lab in ("base", "head")),
        "", "The reference epoch's surface (epoch 0, no reference: the coarse-to-fine band), once each: " + "; ".join(
            f"{lab} wall {x['wall_s']:.1f} s, CPU {x['cpu_s']:.1f} s, peak {x['peak_rss_mb']:.0f} MB"
            for lab, x in r.get("reference_epoch", {}).items()),
        "", "## Same results? (last run of each, file by file)", "", "| file | result |", "|---|---|"]
    for f, e in r["compare"].items():
        lines.append(f"| {f} | {json.dumps(e)} |")
    if r.get("compare_reference_epoch"):
        lines += ["", "The reference epoch's products:", "", "| file | result |", "|---|---|"]
        lines += [f"| {f} | {json.dumps(e)} |" for f, e in r["compare_reference_epoch"].items()]
    return "\n".join(lines) + "\n\n" + NOTES


def main() -> int:
    """Set up once, run base and head alternating, compare their products, write the report."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--base", default=DEFAULT_BASE)
    ap.add_argument("--twin", type=Path, default=None)
    ap.add_argument("--head", default=None, help="a commit to run as the head instead of this tree (a worktree of "
                    "it under /tmp, so that the tree may change while the bench runs)")
    ap.add_argument("--only", choices=("base", "head"), default=None, help="run one side only (profiling)")
    ap.add_argument("--setup-child", nargs=2, metavar=("DATA", "TWIN"))
    ap.add_argument("--child", nargs=3, metavar=("DATA", "TWIN", "OUT"))
    ap.add_argument("--child-first", nargs=3, metavar=("DATA", "TWIN", "OUT"))
    a = ap.parse_args()
    if a.setup_child:
        print(json.dumps(setup(Path(a.setup_child[0]), Path(a.setup_child[1]))))
        return 0
    if a.child:
        print(json.dumps(timed_surface(Path(a.child[0]), Path(a.child[1]), Path(a.child[2]))))
        return 0
    if a.child_first:
        data, twin_dir, out = (Path(x) for x in a.child_first)
        print(json.dumps(timed_surface(data, twin_dir, out, first=True)))
        return 0
    twin = find_twin(a.twin)
    btree, bsha = base_tree(a.base)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    htree = ROOT
    if a.head:
        htree, head = base_tree(a.head)
    dirty = not a.head and bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                                "server", "shared"], cwd=ROOT, capture_output=True, text=True,
                                               check=True).stdout.strip())
    data = OUT / "data"
    if not (data / "products" / f"epoch-{LATER_ID:06d}").is_dir():
        shutil.rmtree(data, ignore_errors=True)
        print("set-up:", child(btree, "--setup-child", str(data), str(twin)), flush=True)
    trees = {"base": btree, "head": htree}
    if a.only:
        trees = {a.only: trees[a.only]}
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in trees}
    for rep in range(a.repeats):
        for label, tree in trees.items():
            res = child(tree, "--child", str(data), str(twin), str(OUT / "runs" / label / "surface"))
            runs[label].append(res)
            print(f"{label} run {rep + 1}: wall {res['wall_s']:.2f} s cpu {res['cpu_s']:.2f} s "
                  f"peak {res['peak_rss_mb']:.0f} MB {res['timings_s']} rss {res['rss_mb_per_phase']}", flush=True)
    if a.only:
        return 0
    first: dict[str, dict[str, Any]] = {}  # the reference epoch's surface once each: its peak is the pyramid's
    for label, tree in trees.items():
        first[label] = child(tree, "--child-first", str(data), str(twin), str(OUT / "runs" / label / "first"))
        print(f"{label} reference epoch: wall {first[label]['wall_s']:.2f} s peak {first[label]['peak_rss_mb']:.0f} MB",
              flush=True)
    doc = {"bench": "surface_speed", "created_utc": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
           "inputs": {"twin": str(twin), "repeats": a.repeats, "reference_epoch": 0, "later_epoch": 1},
           "commits": {"base": bsha, "head": head + ("+uncommitted" if dirty else "")},
           "base": summarise(runs["base"]), "head": summarise(runs["head"]), "reference_epoch": first,
           "compare": compare(OUT / "runs" / "base" / "surface", OUT / "runs" / "head" / "surface")}
    REPORTS.mkdir(parents=True, exist_ok=True)
    doc["compare_reference_epoch"] = compare(OUT / "runs" / "base" / "first", OUT / "runs" / "head" / "first")
    (REPORTS / "surface_speed.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    (REPORTS / "surface_speed.md").write_text(markdown(doc))
    print(markdown(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
