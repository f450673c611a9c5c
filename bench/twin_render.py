"""Bench: digital-twin render time of one stereo pair at full (5616 x 3744) and quarter resolution.

Targets (issue 3): full-resolution pair <= 60 s on 2 cores, quarter-resolution pair <= 5 s. Each case is the
median of REPEATS renders of epoch 1 of the `saxe` scenario (both cameras, JPEG encoded), after the scene
is built and epoch 0 rendered once (warm caches, as in `slopewatch twin render` for every epoch after the
first). Side by side in the same run: one thread vs two threads (one camera each). Scene build time and
the exactness of the full-resolution render (pixel-ray reprojection through the site calibration) are
reported too.

Run: /work/venv/bin/python bench/twin_render.py [--quick]  -> bench/reports/twin_render.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_common import cpu_model

from shared.twin.api import render_pair
from shared.twin.config import scenario_config
from shared.twin.imaging import trace_pixels
from shared.twin.scene import build_scene, scene_for

ROOT = Path(__file__).resolve().parents[1]
REPORTS = ROOT / "bench" / "reports"
REPEATS = 3


def time_case(scale: float, workers: int, repeats: int) -> dict[str, Any]:
    """Median wall time of rendering epoch 1's pair at a scale with a number of threads."""
    build_scene.cache_clear()
    cfg = scenario_config("saxe", seed=1, epochs=4, scale=scale)
    t0 = time.perf_counter()
    scene = scene_for(cfg)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    first = render_pair(scene, 0, workers)
    first_s = time.perf_counter() - t0
    times, cpu = [], []
    caps = first
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        caps = render_pair(scene, 1, workers)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    cam = scene.cameras["left"].model
    return {
        "scale": scale, "workers": workers, "width_px": cam.width_px, "height_px": cam.height_px,
        "scene_build_s": round(build_s, 3), "first_epoch_pair_s": round(first_s, 3),
        "pair_s_runs": [round(t, 3) for t in times], "pair_s_median": round(statistics.median(times), 3),
        "pair_cpu_s_median": round(statistics.median(cpu), 3),
        "jpeg_bytes": {k: len(c.jpeg) for k, c in caps.items()},
        "converged_fraction": {k: round(float(c.truth["converged_fraction"]), 5) for k, c in caps.items()},
    }


def exactness(scale: float) -> dict[str, Any]:
    """Reprojection of traced pixel rays (epoch 2, both cameras) through the written calibration."""
    from shared.geometry.camera import Camera, Pose, camera_from_site
    from shared.geometry.rotation import small_rotation_cam
    from shared.twin.products import rotation_truth, site_config

    scene = scene_for(scenario_config("saxe", seed=1, epochs=4, scale=scale))
    site = site_config(scene)
    out: dict[str, Any] = {}
    rng = np.random.default_rng(0)
    for key in ("left", "right"):
        ref = camera_from_site(site.cameras[key])
        rot = rotation_truth(scene, key, 2)
        d = small_rotation_cam(*(np.radians(rot[a]) for a in ("omega_deg", "phi_deg", "kappa_deg")))
        cam = Camera(ref.model, Pose(ref.pose.centre_m, ref.pose.r_cw @ d))
        uv = np.column_stack([rng.uniform(0, cam.model.width_px - 1, 20000),
                              rng.uniform(0, cam.model.height_px - 1, 20000)])
        hits = trace_pixels(scene, key, 2, uv[:, 0], uv[:, 1])
        xyz = scene.frame.to_world(hits.point_slope[hits.converged].astype(np.float64))
        err = np.linalg.norm(cam.project(xyz) - uv[hits.converged], axis=1)
        out[key] = {"pixels": 20000, "converged": round(float(hits.converged.mean()), 5),
                    "reprojection_px_rms": float(np.sqrt(np.mean(err**2))), "reprojection_px_max": float(err.max())}
    return out


def markdown(rep: dict[str, Any]) -> str:
    """The report as Markdown."""
    lines = ["# Digital twin: render time of one stereo pair", "",
             f"{rep['date_utc']}, {rep['machine']['cpu']} ({rep['machine']['cores']} cores, load average "
             f"{rep['machine']['load_average_start']} at start: other jobs were running), Python "
             f"{rep['machine']['python']}. Scenario `saxe`, seed 1, epoch 1, both cameras rendered and JPEG "
             f"encoded; median of {rep['repeats']} runs after a warm-up epoch.", "",
             "| scale | size | threads | pair median (s) | runs (s) | CPU s (all threads) | first epoch (s) | "
             "scene build (s) | JPEG left/right (bytes) | rays converged |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in rep["cases"]:
        lines.append(f"| {c['scale']} | {c['width_px']} x {c['height_px']} | {c['workers']} | "
                     f"**{c['pair_s_median']}** | {', '.join(str(t) for t in c['pair_s_runs'])} | "
                     f"{c['pair_cpu_s_median']} | "
                     f"{c['first_epoch_pair_s']} | {c['scene_build_s']} | "
                     f"{c['jpeg_bytes']['left']} / {c['jpeg_bytes']['right']} | "
                     f"{min(c['converged_fraction'].values())} |")
    lines += ["", "Targets: full-resolution pair <= 60 s on 2 cores, quarter-resolution pair <= 5 s. Wall times "
              "depend on what else runs; the CPU seconds (summed over threads) do not: on an idle 2-core machine "
              "the wall time with 2 threads is about half of them, with 1 thread about all of them.", ""]
    for name, verdict in rep["verdicts"].items():
        lines.append(f"- {name}: {verdict}")
    lines += ["", f"Peak RSS of the bench process: {rep['peak_rss_mb']} MB.", "",
              "## Exactness at the benchmark scale", "",
              "20 000 random pixels per camera at epoch 2 traced to the surface, the hits projected back through "
              "the site.toml calibration and the truth rotation:", "",
              "| camera | converged | reprojection RMS (px) | max (px) |", "|---|---|---|---|"]
    for key, e in rep["exactness"].items():
        lines.append(f"| {key} | {e['converged']} | {e['reprojection_px_rms']:.2e} | {e['reprojection_px_max']:.2e} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    """Run the cases and write the report."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="quarter resolution only, one run")
    args = parser.parse_args()
    repeats = 1 if args.quick else REPEATS
    load = os.getloadavg()
    cases = [time_case(0.25, 1, repeats), time_case(0.25, 2, repeats)]
    if not args.quick:
        cases.append(time_case(1.0, 2, repeats))
    full = [c for c in cases if c["scale"] == 1.0]
    quarter = [c for c in cases if c["scale"] == 0.25 and c["workers"] == 2]
    verdicts = {}
    if full:
        t = full[0]["pair_s_median"]
        verdicts["full resolution, 2 threads"] = f"{t} s ({'meets' if t <= 60 else 'misses'} the 60 s target)"
    t = quarter[0]["pair_s_median"]
    verdicts["quarter resolution, 2 threads"] = f"{t} s ({'meets' if t <= 5 else 'misses'} the 5 s target)"
    rep = {
        "bench": "twin_render", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
                    "load_average_start": [round(x, 2) for x in load]},
        "repeats": repeats, "cases": cases, "verdicts": verdicts,
        "exactness": exactness(1.0 if full else 0.25),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
    }
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / "twin_render.json").write_text(json.dumps(rep, indent=2) + "\n")
    (REPORTS / "twin_render.md").write_text(markdown(rep))
    print(markdown(rep))


if __name__ == "__main__":
    main()
