"""Benchmark: box-rotation correction on the digital twin, 3-DoF vs 8-DoF vs 4-DoF on the same epochs.

Scenarios (shared/twin): saxe (seed 002 attitude noise sigma 0.004/0.0022/0.007 deg, rare jumps), jump
(a forced 0.1-0.2 deg rotation of both boxes at epoch N//2), fog and snow (every epoch >= 1: must be
rejected). Each epoch's picture is rendered with render_capture (nothing kept on disk), decoded from its
JPEG like a real upload, and stabilised against epoch 0 with the site's stable-area mask and calibration.
Errors are the recovered (omega, phi, kappa) minus the twin's true box rotation (same convention:
small_rotation_cam in the OpenCV camera frame, R_cw(epoch) = R_cw(ref) dR).
Times: per-call wall time of stabilise() (decode excluded), median over epochs.
Writes bench/reports/stabilise_twin_<tag>.json and .md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.epoch.files import camera_model_of, stable_mask_from_site  # noqa: E402
from server.pipeline.stabilise import stabilise  # noqa: E402
from shared.fsutil import atomic_write_text  # noqa: E402
from shared.twin.api import render_capture  # noqa: E402
from shared.twin.config import scenario_config  # noqa: E402
from shared.twin.products import site_config  # noqa: E402
from shared.twin.scene import scene_for  # noqa: E402

MODELS = ("rotation", "homography", "rotation-focal")


def decode(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img is not None
    return img


def run_scenario(name: str, epochs: int, scale: float, seed: int, cameras: list[str], models: list[str],
                 ) -> list[dict[str, Any]]:
    cfg = scenario_config(name, seed=seed, epochs=epochs, scale=scale)
    site = site_config(scene_for(cfg))
    rows = []
    for key in cameras:
        cam = camera_model_of(site.cameras[key])
        mask = stable_mask_from_site(site, key)
        ref = decode(render_capture(cfg, key, 0).jpeg)
        for e in range(1, epochs):
            t0 = time.perf_counter()
            cap = render_capture(cfg, key, e)
            render_s = time.perf_counter() - t0
            img = decode(cap.jpeg)
            truth = cap.truth["rotation"]
            true = np.array([truth["omega_deg"], truth["phi_deg"], truth["kappa_deg"]])
            for model in models:
                t0 = time.perf_counter()
                res = stabilise(ref, img, cam, mask, model, rng=e)  # type: ignore[arg-type]
                el = time.perf_counter() - t0
                err = (np.array(res.rotation_deg) - true).tolist() if res.verdict == "ok" else None
                rows.append({"scenario": name, "camera": key, "epoch": e, "weather": cap.truth["weather"],
                             "model": model, "verdict": res.verdict, "reason": res.reason,
                             "true_deg": true.tolist(), "error_deg": err, "inliers": res.inliers,
                             "matches": res.matches, "residual_px": res.residual_px, "coverage": res.coverage,
                             "focal_scale": res.focal_scale, "seconds": el, "render_s": render_s})
                print(f"{name} {key} {e:3d} {model:14s} {res.verdict:8s} "
                      f"{'' if err is None else np.round(err, 6).tolist()} {res.inliers} {el:.2f}s "
                      f"(render {render_s:.1f}s) "
                      f"{res.reason}",
                      flush=True)
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    keys = sorted({(r["scenario"], r["model"]) for r in rows})
    for scen, model in keys:
        sel = [r for r in rows if r["scenario"] == scen and r["model"] == model]
        ok = [r for r in sel if r["verdict"] == "ok"]
        errs = np.array([r["error_deg"] for r in ok]) if ok else np.empty((0, 3))
        jumps = [r for r in ok if max(abs(v) for v in r["true_deg"]) > 0.05]
        jerr = np.array([r["error_deg"] for r in jumps]) if jumps else np.empty((0, 3))
        s: dict[str, Any] = {
            "scenario": scen, "model": model, "epochs": len(sel), "accepted": len(ok),
            "rejected": len(sel) - len(ok),
            "reasons": dict(Counter(r["reason"].split(";")[-1].split(":")[0].strip()
                                    for r in sel if r["verdict"] != "ok")),
            "rms_error_deg": (np.sqrt(np.mean(errs**2, axis=0)).tolist() if len(errs) else None),
            "max_abs_error_deg": (np.abs(errs).max(axis=0).tolist() if len(errs) else None),
            "jump_epochs": len(jumps),
            "jump_rms_error_deg": (np.sqrt(np.mean(jerr**2, axis=0)).tolist() if len(jerr) else None),
            "median_inliers": statistics.median([r["inliers"] for r in sel]),
            "median_residual_px": (statistics.median([r["residual_px"] for r in ok]) if ok else None),
            "median_seconds": statistics.median([r["seconds"] for r in sel]),
            "median_render_s": statistics.median([r["render_s"] for r in sel]),
        }
        out.append(s)
    return out


def fmt(v: Any, n: int = 6) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return " / ".join(f"{x:.{n}f}" for x in v)
    return f"{v:.{n}f}" if isinstance(v, float) else str(v)


def write_report(rep: dict[str, Any], tag: str) -> None:
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"stabilise_twin_{tag}.json", json.dumps(rep, indent=1, allow_nan=True))
    load = ", ".join(f"{v:.1f}" for v in rep["load_average_1_5_15"])
    lines = [f"# Stabilisation on the digital twin ({tag})", "",
             f"{rep['date_utc']}, {rep['machine']['platform']}, {rep['machine']['cpus']} CPUs shared with other "
             f"jobs (load average {load} at the end: times are inflated accordingly). "
             f"Image scale {rep['scale']} ({rep['width_px']} x {rep['height_px']} px, f = "
             f"{rep['focal_px']:.1f} px), seed {rep['seed']}, cameras {', '.join(rep['cameras'])}. "
             "Errors: recovered minus true box rotation (omega / phi / kappa, degrees); accepted epochs only.", "",
             "| scenario | model | epochs | accepted | rejected (reason) | RMS error deg | max abs error deg | "
             "jump epochs: RMS error | median inliers | median residual px | median s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in rep["summary"]:
        reasons = "; ".join(f"{k}: {v}" for k, v in s["reasons"].items()) or "-"
        lines.append(f"| {s['scenario']} | {s['model']} | {s['epochs']} | {s['accepted']} | {s['rejected']} "
                     f"({reasons}) | {fmt(s['rms_error_deg'])} | {fmt(s['max_abs_error_deg'])} | "
                     f"{s['jump_epochs']}: {fmt(s['jump_rms_error_deg'])} | {s['median_inliers']} | "
                     f"{fmt(s['median_residual_px'], 3)} | {s['median_seconds']:.2f} |")
    lines += ["", "Target (issue 4): rotation error <= 0.0005 deg RMS per axis for the seed's sigma and for 0.2 deg "
              "jumps; fog/snow epochs rejected, none accepted.", "",
              f"Command: `{rep['command']}`"]
    atomic_write_text(out / f"stabilise_twin_{tag}.md", "\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--epochs", type=int, default=21, help="epochs including the reference epoch 0")
    ap.add_argument("--weather-epochs", type=int, default=6, help="epochs for the fog and snow scenarios")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scenarios", default="saxe,jump,fog,snow")
    ap.add_argument("--cameras", default="left,right")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--tag", default="quarter")
    ap.add_argument("--resummarise", action="store_true", help="rebuild the report of --tag from its JSON rows")
    args = ap.parse_args()
    if args.resummarise:
        path = ROOT / "bench" / "reports" / f"stabilise_twin_{args.tag}.json"
        old = json.loads(path.read_text())
        old["summary"] = summarise(old["rows"])
        write_report(old, args.tag)
        return 0
    cameras = args.cameras.split(",")
    models = args.models.split(",")
    rows: list[dict[str, Any]] = []
    cfg = scenario_config("saxe", seed=args.seed, epochs=2, scale=args.scale)
    cam = site_config(scene_for(cfg)).cameras[cameras[0]]
    rep: dict[str, Any] = {}
    for scen in args.scenarios.split(","):
        n = args.weather_epochs if scen in ("fog", "snow") else args.epochs
        rows += run_scenario(scen, n, args.scale, args.seed, cameras, models)
        rep = report(args, rows, cam, cameras, models)
        write_report(rep, args.tag)  # after every scenario, so a long run leaves partial results
    for s in rep["summary"]:
        print(s["scenario"], s["model"], s["accepted"], "/", s["epochs"], fmt(s["rms_error_deg"]),
              math.nan if s["median_seconds"] is None else round(s["median_seconds"], 2))
    return 0


def report(args: argparse.Namespace, rows: list[dict[str, Any]], cam: Any, cameras: list[str],
           models: list[str]) -> dict[str, Any]:
    return {"date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count(),
                       "opencv": cv2.__version__},
           "scale": args.scale, "width_px": cam.width_px, "height_px": cam.height_px, "focal_px": cam.fx_px,
           "seed": args.seed, "cameras": cameras, "models": models,
           "command": "python " + " ".join(sys.argv),
           "load_average_1_5_15": list(os.getloadavg()),
           "summary": summarise(rows), "rows": rows}


if __name__ == "__main__":
    sys.exit(main())
