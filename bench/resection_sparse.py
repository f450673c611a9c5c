"""Benchmark: resection with sparse or noisy control (issue #29 part 6), before / after in one run.

Synthetic: a narrow-angle camera (5616 x 3744 px, f 7800 px, with distortion) 570 m from a slope, n control
points 480-700 m away spread over the frame, Gaussian image noise, optionally one point off by 60-100 px.
Methods: "before #29" (SQPnP + LM on all points when n <= 5, OpenCV RANSAC from 6 points: the code this replaces,
re-run here); "free" (the new subset search, 6 DoF); "surveyed centre" (--fix-centre, centre known to 3 cm);
"weighted centre" (--centre-sigma-m 0.03). Real: Belvedere cam1 / cam2 epoch 0, the 4 surveyed targets, each in
turn moved by (+40, -30) px, free and with the repository's Metashape centre (weighted: sigma 0.5 m; it is a
model's centre, not a survey, and for cam2 it is 3.7 m from the free resection through the 4 targets).
Writes bench/reports/resection_sparse.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.pipeline.resection import ResectionError, resect  # noqa: E402
from shared.fsutil import atomic_write_text  # noqa: E402
from shared.geometry.camera import Camera, CameraModel, Pose  # noqa: E402
from shared.geometry.rotation import look_at_r_cw  # noqa: E402

MODEL = CameraModel(5616, 3744, 7800.0, 7800.0, 2810.0, 1870.0, k1=-0.04, k2=0.08, p1=2e-5, p2=-1e-5)
UTM = np.array([343_800.0, 5_076_300.0, 1_850.0])
TARGETS = ROOT / "tests" / "data" / "icepy4d-targets"
CENTRES = {"cam1": [151.962, 99.065, 91.643], "cam2": [309.261, 301.051, 135.008]}
EPOCH0 = {"cam1": "IMG_2637", "cam2": "IMG_1112"}
REAL_CENTRE_SIGMA_M = 0.5  # the repository's centres come from a Metashape model, not from a survey
METHODS = ("before #29", "free", "surveyed centre", "weighted centre")


def scene(rng: np.random.Generator, n: int) -> tuple[Camera, np.ndarray]:
    centre = UTM + np.array([0.0, -570.0, -30.0])
    cam = Camera(MODEL, Pose(centre, look_at_r_cw(centre, UTM + rng.normal(0.0, 5.0, 3), 0.01)))
    uv = rng.uniform([200, 200], [5400, 3500], size=(n, 2))
    return cam, centre + cam.rays(uv) * rng.uniform(480.0, 700.0, n)[:, None]


def old_resect(xyz: np.ndarray, uv: np.ndarray, model: CameraModel, threshold_px: float = 4.0) -> Pose:
    """The resection before #29 (server/pipeline/resection.py at 56d0204), pose only."""
    cv2.setRNGSeed(0)
    offset = xyz.mean(axis=0)
    obj = xyz - offset
    k, d = model.k_matrix, model.dist_coeffs
    n = len(xyz)
    if n >= 6:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, uv, k, d, iterationsCount=2000, reprojectionError=threshold_px,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
        if not ok or inl is None:
            raise ResectionError("no consistent subset of control points")
        sel = np.zeros(n, bool)
        sel[inl.ravel().astype(np.intp)] = True
    else:
        ok, rvec, tvec = cv2.solvePnP(obj, uv, k, d, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise ResectionError("resection failed")
        sel = np.ones(n, bool)
    rvec, tvec = cv2.solvePnPRefineLM(obj[sel], uv[sel], k, d, rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-12))
    r_wc, _ = cv2.Rodrigues(rvec)
    return Pose(-r_wc.T @ np.asarray(tvec, float).ravel() + offset, np.asarray(r_wc.T, float))


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def solve(method: str, xyz: np.ndarray, uv: np.ndarray, model: CameraModel, centre: np.ndarray,
          sigma_px: float, labels: list[str] | None = None,
          centre_sigma_m: float = 0.03) -> tuple[Pose | None, list[bool] | None, str]:
    try:
        if method == "before #29":
            return old_resect(xyz, uv, model), None, ""
        kw: dict[str, Any] = {}
        if method != "free":
            kw["fix_centre_m"] = centre
        if method == "weighted centre":
            kw["centre_sigma_m"] = centre_sigma_m
        res = resect(xyz, uv, model, sigma_px=sigma_px, labels=labels, **kw)
        return res.pose, res.inliers.tolist(), ""
    except ResectionError as exc:
        return None, None, str(exc)


def synthetic(trials: int) -> list[dict[str, Any]]:
    rows = []
    for n in (4, 5, 6):
        for noise in (0.5, 1.5):
            for gross in (False, True):
                for t in range(trials):
                    rng = np.random.default_rng(1000 * n + 100 * int(gross) + 10 * int(noise * 2) + t)
                    cam, xyz = scene(rng, n)
                    uv = cam.project(xyz) + rng.normal(0.0, noise, (n, 2))
                    bad = int(rng.integers(0, n)) if gross else -1
                    if gross:
                        d = rng.normal(size=2)
                        uv[bad] += d / np.linalg.norm(d) * rng.uniform(60.0, 100.0)
                    surveyed = cam.pose.centre_m + rng.normal(0.0, 0.03, 3)
                    for method in METHODS:
                        pose, inl, err = solve(method, xyz, uv, MODEL, surveyed, noise)
                        why = err.split(" at --threshold-px")[0] if err else ""  # the kind; real rows keep it all
                        row: dict[str, Any] = {"n": n, "noise_px": noise, "gross": gross, "trial": t, "method": method,
                                               "refused": pose is None, "reason": why}
                        if pose is not None:
                            row["attitude_error_deg"] = angle_deg(pose.r_cw, cam.pose.r_cw)
                            row["centre_error_m"] = float(np.linalg.norm(pose.centre_m - cam.pose.centre_m))
                            truth = [i != bad for i in range(n)]
                            row["flags_right"] = None if inl is None else inl == truth
                        rows.append(row)
    return rows


def _camera_txt(path: Path) -> CameraModel:
    v = [float(x) for x in path.read_text().split()]
    k = np.array(v[2:11]).reshape(3, 3)
    return CameraModel(int(v[0]), int(v[1]), k[0, 0], k[1, 1], k[0, 2], k[1, 2], *v[11:16])


def real() -> list[dict[str, Any]]:
    world = {r.split(",")[0]: [float(x) for x in r.split(",")[1:]]
             for r in (TARGETS / "target_world.csv").read_text().splitlines()[1:]}
    rows = []
    for cam_name, image in EPOCH0.items():
        model = _camera_txt(TARGETS / f"{cam_name}.txt")
        img = {r.split(",")[0]: [float(x) for x in r.split(",")[1:]]
               for r in (TARGETS / f"{image}.csv").read_text().splitlines()[1:]}
        labels = sorted(set(world) & set(img))
        xyz = np.array([world[k] for k in labels])
        for bad in [None, *labels]:
            uv = np.array([img[k] for k in labels])
            if bad is not None:
                uv[labels.index(bad)] += [40.0, -30.0]
            for method in METHODS:
                pose, inl, err = solve(method, xyz, uv, model, np.array(CENTRES[cam_name]), 1.0, labels,
                                       REAL_CENTRE_SIGMA_M)
                row: dict[str, Any] = {"camera": cam_name, "moved": bad, "method": method, "refused": pose is None,
                                       "reason": err}
                if pose is not None:
                    row["centre_from_metashape_m"] = float(np.linalg.norm(pose.centre_m - CENTRES[cam_name]))
                    row["outliers"] = None if inl is None else [k for k, i in zip(labels, inl, strict=True) if not i]
                rows.append(row)
    return rows


def _stat(vals: list[float], q: float) -> str:
    return "-" if not vals else f"{np.percentile(vals, q):.4f}"


def report(syn: list[dict[str, Any]], rl: list[dict[str, Any]], trials: int, command: str, now: str) -> list[str]:
    lines = ["# Resection with sparse or noisy control (issue #29 part 6): before / after", "",
             f"{now}, `{command}`, {platform.platform()}, {os.cpu_count()} CPUs shared with other jobs.", "",
             *__doc__.splitlines()[2:9], "",
             f"## Synthetic, {trials} trials per row", "",
             "Attitude error: angle between the recovered and the true rotation. 'Wrong flags': accepted with an "
             "inlier set that is not exactly the good points. A refusal is counted separately (it is the right "
             "answer when the data cannot tell).", "",
             "| n | noise px | gross point | method | refused | wrong flags | attitude error deg median / p90 / max |"
             " centre error m median |",
             "|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["n"], r["noise_px"], r["gross"]) for r in syn})
    for n, noise, gross in keys:
        for method in METHODS:
            sel = [r for r in syn if (r["n"], r["noise_px"], r["gross"], r["method"]) == (n, noise, gross, method)]
            ok = [r for r in sel if not r["refused"]]
            att = [r["attitude_error_deg"] for r in ok]
            cen = [r["centre_error_m"] for r in ok]
            wrong = sum(1 for r in ok if r.get("flags_right") is False)
            flags = "-" if method == "before #29" else str(wrong)
            lines.append(f"| {n} | {noise} | {'yes' if gross else 'no'} | {method} | "
                         f"{len(sel) - len(ok)} / {len(sel)} | {flags} | {_stat(att, 50)} / {_stat(att, 90)} / "
                         f"{_stat(att, 100)} | {_stat(cen, 50)} |")
    lines += ["", "## Real: Belvedere epoch 0, 4 surveyed targets, one moved by (+40, -30) px", "",
              "| camera | moved | method | result | centre vs Metashape m |", "|---|---|---|---|---|"]
    for r in rl:
        if r["refused"]:
            result = f"refused: {r['reason']}"
        elif r["outliers"] is None:
            result = "accepted (no outlier test)"
        else:
            result = f"accepted, outliers {', '.join(r['outliers']) or 'none'}"
        centre = "-" if r["refused"] else f"{r['centre_from_metashape_m']:.2f}"
        lines.append(f"| {r['camera']} | {r['moved'] or 'none'} | {r['method']} | {result} | {centre} |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30)
    args = ap.parse_args()
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    command = "python " + " ".join(sys.argv)
    t0 = time.perf_counter()
    syn, rl = synthetic(args.trials), real()
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    groups: dict[tuple[int, float, bool, str], list[dict[str, Any]]] = {}
    for r in syn:
        groups.setdefault((r["n"], r["noise_px"], r["gross"], r["method"]), []).append(r)
    compact = [{"n": n, "noise_px": noise, "gross": gross, "method": method, "trials": len(rs),
                "refused": {why: sum(1 for r in rs if r["refused"] and r["reason"] == why)
                            for why in sorted({r["reason"] for r in rs if r["refused"]})},
                "wrong_flags": sum(1 for r in rs if r.get("flags_right") is False),
                "attitude_error_deg": [round(r["attitude_error_deg"], 6) for r in rs if not r["refused"]],
                "centre_error_m": [round(r["centre_error_m"], 4) for r in rs if not r["refused"]]}
               for (n, noise, gross, method), rs in groups.items()]
    clean = json.loads(json.dumps({"synthetic": compact, "real": rl}), parse_constant=lambda c: None)
    rep = {"date_utc": now, "command": command, "seconds": time.perf_counter() - t0,
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, **clean}
    atomic_write_text(out / "resection_sparse.json", json.dumps(rep, indent=1, allow_nan=False))
    lines = report(syn, rl, args.trials, command, now)
    atomic_write_text(out / "resection_sparse.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
