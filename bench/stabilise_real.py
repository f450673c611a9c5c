"""Benchmark: stabilisation on real pictures, 3-DoF vs 8-DoF vs 4-DoF side by side in the same run.

Data (../shared/data, see each SOURCE.txt):
  oxford-graf       graf1 -> graf3 with the true homography H13: transfer error of each model's H against H13
                    over the part of graf1 that graf3 sees (a plane seen from two places: only 8 DoF fits).
  leuven            A vs B (a wide-baseline pair: must be rejected by the rotation models) and A vs A rotated
                    by a known R with a strong exposure change (gamma 1.6, gain 0.7): angle error.
  icepy4d-belvedere two fixed cameras, epochs 1..3 against epoch 0 (1200 x 800 px, calibration scaled from
                    6012 x 4008): rotation, inliers, residuals; surveyed targets: distance of each target from
                    its epoch-0 image position before and after the correction.
Times: median of --runs runs of stabilise() per case. Writes bench/reports/stabilise_real.json and .md.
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
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.pipeline.stabilise import MODELS, Stabilisation, stabilise  # noqa: E402
from shared.fsutil import atomic_write_text  # noqa: E402
from shared.geometry.camera import CameraModel  # noqa: E402
from shared.geometry.rotation import small_rotation_cam  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
H13 = np.array([[7.6285898e-01, -2.9922929e-01, 2.2567123e02], [3.3443473e-01, 1.0143901e00, -7.6999973e01],
                [3.4663091e-04, -1.4364524e-05, 1.0]])


def gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"cannot read {path}")
    return np.asarray(img, np.uint8)


def timed(runs: int, ref: np.ndarray, img: np.ndarray, cam: CameraModel, model: str,
          mask: np.ndarray | None = None) -> tuple[Stabilisation, float]:
    times = []
    res = None
    for i in range(runs):
        t0 = time.perf_counter()
        res = stabilise(ref, img, cam, mask, model, rng=i)  # type: ignore[arg-type]
        times.append(time.perf_counter() - t0)
    assert res is not None
    return res, statistics.median(times)


def transfer(h: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(uv.reshape(-1, 1, 2).astype(float), h).reshape(-1, 2)


def base_row(res: Stabilisation, sec: float) -> dict[str, Any]:
    return {"model": res.model, "verdict": res.verdict, "reason": res.reason, "inliers": res.inliers,
            "matches": res.matches, "residual_px": res.residual_px, "coverage": res.coverage,
            "rotation_deg": list(res.rotation_deg), "focal_scale": res.focal_scale, "seconds": sec}


def graf(runs: int) -> list[dict[str, Any]]:
    d = DATA / "oxford-graf-homography"
    g1, g3 = gray(d / "graf1.png"), gray(d / "graf3.png")
    cam = CameraModel(800, 640, 800.0, 800.0, 399.5, 319.5)
    v, u = np.mgrid[20:640:20, 20:800:20]
    grid = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    truth = transfer(H13, grid)
    seen = (truth[:, 0] >= 0) & (truth[:, 0] < 800) & (truth[:, 1] >= 0) & (truth[:, 1] < 640)
    rows = []
    for model in MODELS:
        res, sec = timed(runs, g3, g1, cam, model)
        row = base_row(res, sec)
        err = np.linalg.norm(transfer(res.homography, grid[seen]) - truth[seen], axis=1)
        row.update({"case": "graf1->graf3", "h_transfer_median_px": float(np.median(err)),
                    "h_transfer_p90_px": float(np.percentile(err, 90))})
        rows.append(row)
    return rows


def leuven(runs: int) -> list[dict[str, Any]]:
    d = DATA / "leuven-pair-intrinsics"
    a, b = gray(d / "leuvenA.jpg"), gray(d / "leuvenB.jpg")
    cam = CameraModel(751, 563, 651.4462353114224, 653.7348054191838, 376.27522319223914, 280.1106539526218)
    angles = (0.15, -0.1, 0.05)
    r = small_rotation_cam(*(math.radians(x) for x in angles))
    k = cam.k_matrix
    moved = cv2.warpPerspective(a, k @ r @ np.linalg.inv(k), (751, 563),
                                flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    lit = np.clip(255.0 * (moved / 255.0) ** 1.6 * 0.7 + 12.0, 0, 255).astype(np.uint8)
    rows = []
    for model in MODELS:
        res, sec = timed(runs, a, b, cam, model)
        rows.append({**base_row(res, sec), "case": "leuvenA vs leuvenB (wide baseline)"})
        res, sec = timed(runs, a, lit, cam, model)
        err = (np.array(res.rotation_deg) - angles).tolist() if res.verdict == "ok" else None
        rows.append({**base_row(res, sec), "case": "leuvenA vs A rotated + exposure change", "error_deg": err,
                     "note": "synthetic warp uses cv2.warpPerspective (1/32 px coordinate quantisation)"})
    return rows


def _camera_txt(path: Path) -> CameraModel:
    v = [float(x) for x in path.read_text().split()]
    k = np.array(v[2:11]).reshape(3, 3)
    return CameraModel(int(v[0]), int(v[1]), k[0, 0], k[1, 1], k[0, 2], k[1, 2], v[11], v[12], v[13], v[14], v[15])


def _targets(path: Path, factor: float) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines()[1:]:
        lab, x, y = line.split(",")
        out[lab] = (np.array([float(x), float(y)]) + 0.5) / factor - 0.5
    return out


def _apply_to_points(res: Stabilisation, cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Image (distorted) pixels -> reference (distorted) pixels through the fitted correction."""
    xy = cam.pixels_to_normalised(uv)
    und = cam.normalised_to_pixels(xy, distort=False)
    mapped = transfer(res.homography, und)
    back = np.column_stack([(mapped[:, 0] - cam.cx_px) / cam.fx_px, (mapped[:, 1] - cam.cy_px) / cam.fy_px])
    return cam.normalised_to_pixels(back, distort=True)


# Assumed stable areas (the glacier and its debris move): distant mountains, in 1200 x 800 px.
BELVEDERE_STABLE = {"cam1": (0, 0, 660, 300), "cam2": (0, 0, 1200, 200)}


def belvedere(runs: int) -> list[dict[str, Any]]:
    d = DATA / "icepy4d-belvedere" / "assets"
    rows = []
    for cam_name, images in (("cam1", ["IMG_2637", "IMG_2658", "IMG_2671", "IMG_2687"]),
                             ("cam2", ["IMG_1112", "IMG_1133", "IMG_1146", "IMG_1162"])):
        x0, y0, x1, y1 = BELVEDERE_STABLE[cam_name]
        full = _camera_txt(d / "calib" / f"{cam_name}.txt")
        ref = gray(d / "img" / cam_name / f"{images[0]}.jpg")
        factor = full.width_px / ref.shape[1]
        cam = full.scaled(1.0 / factor)
        t0 = _targets(d / "targets" / f"{images[0]}.csv", factor)
        stable = np.zeros(ref.shape, np.uint8)
        stable[y0:y1, x0:x1] = 255
        for e, name in enumerate(images[1:], start=1):
            img = gray(d / "img" / cam_name / f"{name}.jpg")
            tk = _targets(d / "targets" / f"{name}.csv", factor)
            labels = sorted(set(t0) & set(tk))
            before = np.array([tk[k] for k in labels])
            ref_pos = np.array([t0[k] for k in labels])
            for model, mask in [("rotation", None), *((m, stable) for m in MODELS)]:
                res, sec = timed(runs, ref, img, cam, model, mask)
                where = "whole frame" if mask is None else "mountain mask"
                row = {**base_row(res, sec), "case": f"belvedere {cam_name} epoch {e} vs 0 ({where})", "image": name,
                       "targets": labels,
                       "target_offset_before_px": np.linalg.norm(before - ref_pos, axis=1).tolist()}
                if res.verdict == "ok" or res.inliers >= 4:
                    after = _apply_to_points(res, cam, before) if res.verdict == "ok" else None
                    row["target_offset_after_px"] = (np.linalg.norm(after - ref_pos, axis=1).tolist()
                                                     if after is not None else None)
                rows.append(row)
    return rows


def fmt(v: Any, n: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return " / ".join(fmt(x, n) for x in v)
    if isinstance(v, float):
        return f"{v:.{n}f}"
    return str(v)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    rows = graf(args.runs) + leuven(args.runs) + belvedere(args.runs)
    rep = {"date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count(),
                       "opencv": cv2.__version__, "note": "2 cores shared with other jobs"},
           "runs": args.runs, "command": "python " + " ".join(sys.argv), "rows": rows}
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "stabilise_real.json", json.dumps(rep, indent=1))
    lines = ["# Stabilisation on real pictures: 3-DoF vs 8-DoF vs 4-DoF", "",
             f"{rep['date_utc']}, {rep['machine']['platform']}, {rep['machine']['cpus']} CPUs (shared with other "
             f"jobs), OpenCV {cv2.__version__}; times are medians of {args.runs} runs. Angles omega / phi / kappa "
             "in degrees (OpenCV camera frame).", "",
             "Inliers count every full-resolution point (SIFT inliers plus tracked corners); matches are SIFT "
             "matches. Belvedere masks are assumptions (distant mountains; the glacier and its debris move): "
             f"{BELVEDERE_STABLE} px of the 1200 x 800 images.", "",
             "| case | model | verdict | inliers / matches | residual px | coverage | rotation deg | extra | s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        extra = ""
        if "h_transfer_median_px" in r:
            extra = f"H vs true H13: median {r['h_transfer_median_px']:.2f} px, p90 {r['h_transfer_p90_px']:.2f} px"
        elif "error_deg" in r:
            extra = f"angle error {fmt(r['error_deg'], 5)}"
        elif "target_offset_before_px" in r:
            extra = (f"targets {','.join(r['targets'])}: before {fmt(r['target_offset_before_px'], 2)} px, "
                     f"after {fmt(r.get('target_offset_after_px'), 2)} px")
        if r["model"] == "rotation-focal" and r["verdict"] == "ok":
            extra += f"; focal scale {r['focal_scale']:+.2e}"
        verdict = r["verdict"] if not r["reason"] else f"{r['verdict']}: {r['reason']}"
        lines.append(f"| {r['case']} | {r['model']} | {verdict} | {r['inliers']} / {r['matches']} | "
                     f"{fmt(r['residual_px'], 3)} | {r['coverage']:.2f} | {fmt(r['rotation_deg'], 4)} | {extra} | "
                     f"{r['seconds']:.2f} |")
    lines += ["", f"Command: `{rep['command']}`"]
    atomic_write_text(out / "stabilise_real.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
