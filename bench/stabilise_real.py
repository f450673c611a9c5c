"""Benchmark: stabilisation on real pictures, 3-DoF vs 8-DoF vs 4-DoF side by side in the same run.

Data (../shared/data, see each SOURCE.txt):
  oxford-graf       graf1 -> graf3 with the true homography H13: transfer error of each model's H against H13
                    over the part of graf1 that graf3 sees (a plane seen from two places: only 8 DoF fits).
  leuven            A vs B (a wide-baseline pair: must be rejected by the rotation models) and A vs A rotated
                    by a known R with a strong exposure change (gamma 1.6, gain 0.7): angle error.
  icepy4d-belvedere two fixed cameras, epochs 1..3 against epoch 0 (1200 x 800 px, calibration scaled from
                    6012 x 4008): rotation, inliers, residuals; surveyed targets: distance of each target from
                    its epoch-0 image position before and after the correction. Stable mask: hand-drawn
                    polygons in bench/data/belvedere_masks.json minus a disc around every target (held out);
                    also the whole frame, and a rotation fitted to the targets themselves (noise floor).
Times: median of --runs runs of stabilise() per case. Writes bench/reports/stabilise_real.json and .md;
--only NAME (repeatable) re-runs just those cases and keeps the other cases' rows from the existing report.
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

from bench_common import SHARED_DATA  # noqa: E402

from server.pipeline.rotation_solver import kabsch  # noqa: E402
from server.pipeline.stabilise import (  # noqa: E402
    MODELS,
    Stabilisation,
    StabiliseParams,
    rotation_to_opk_deg,
    stabilise,
)
from shared.fsutil import atomic_write_text  # noqa: E402
from shared.geometry.camera import CameraModel  # noqa: E402
from shared.geometry.rotation import small_rotation_cam  # noqa: E402

DATA = SHARED_DATA
H13 = np.array([[7.6285898e-01, -2.9922929e-01, 2.2567123e02], [3.3443473e-01, 1.0143901e00, -7.6999973e01],
                [3.4663091e-04, -1.4364524e-05, 1.0]])


def gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"cannot read {path}")
    return np.asarray(img, np.uint8)


def timed(runs: int, ref: np.ndarray, img: np.ndarray, cam: CameraModel, model: str,
          mask: np.ndarray | None = None, params: StabiliseParams | None = None) -> tuple[Stabilisation, float]:
    times = []
    res = None
    for i in range(runs):
        t0 = time.perf_counter()
        res = stabilise(ref, img, cam, mask, model, rng=i, params=params)  # type: ignore[arg-type]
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


def _apply_to_points(h: np.ndarray, cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Image (distorted) pixels -> reference (distorted) pixels through a correction H (undistorted px)."""
    xy = cam.pixels_to_normalised(uv)
    und = cam.normalised_to_pixels(xy, distort=False)
    mapped = transfer(h, und)
    back = np.column_stack([(mapped[:, 0] - cam.cx_px) / cam.fx_px, (mapped[:, 1] - cam.cy_px) / cam.fy_px])
    return cam.normalised_to_pixels(back, distort=True)


def _bearings(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    b = np.column_stack([cam.pixels_to_normalised(uv), np.ones(len(uv))])
    out: np.ndarray = b / np.linalg.norm(b, axis=1, keepdims=True)
    return out


BELVEDERE_MASKS = ROOT / "bench" / "data" / "belvedere_masks.json"
BELVEDERE_IMAGES = {"cam1": ["IMG_2637", "IMG_2658", "IMG_2671", "IMG_2687"],
                    "cam2": ["IMG_1112", "IMG_1133", "IMG_1146", "IMG_1162"]}
# The old assumed mask (distant mountains only): every epoch was rejected with it, because those areas are
# mostly snow that melts between the epochs (kept in the report's history, no longer run).
BELVEDERE_OLD_BOXES = {"cam1": (0, 0, 660, 300), "cam2": (0, 0, 1200, 200)}
# Bench-only detector setting for 1200 x 800 images: production keeps max_features = 2500. With the
# default, cam2 epochs 1 and 3 get only 28 and 24 SIFT matches inside the stable mask (< min_inliers = 30,
# which is NOT lowered); more SIFT features inside the same mask give 200-700 matches. Acceptance thresholds
# (min_inliers, min_coverage, max_residual_px) stay at the production defaults.
BELVEDERE_PARAMS = StabiliseParams(max_features=8000)


def belvedere_mask(cam_name: str, shape: tuple[int, int], holes: list[np.ndarray]) -> np.ndarray:
    """Stable-area mask: the hand-drawn polygons of bench/data/belvedere_masks.json minus a disc around
    every surveyed target (so the targets used to check the correction are never fitted on)."""
    cfg = json.loads(BELVEDERE_MASKS.read_text())
    assert tuple(cfg["image_size"]) == (shape[1], shape[0]), cfg["image_size"]
    m = np.zeros(shape, np.uint8)
    for poly in cfg["cameras"][cam_name].values():
        cv2.fillPoly(m, [np.array(poly, np.int32)], 255)
    r = int(cfg["hold_out_radius_px"])
    for uv in holes:
        cv2.circle(m, (round(float(uv[0])), round(float(uv[1]))), r, 0, -1)
    return m


def _offsets(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    d = a - b
    n = np.linalg.norm(d, axis=1)
    return {"px": n.tolist(), "vec_px": d.tolist(), "rms_px": float(np.sqrt(np.mean(n**2)))}


def belvedere(runs: int) -> list[dict[str, Any]]:
    """Each camera, epochs 1..3 against epoch 0, under three configurations (see the report text)."""
    d = DATA / "icepy4d-belvedere" / "assets"
    rows = []
    for cam_name, images in BELVEDERE_IMAGES.items():
        full = _camera_txt(d / "calib" / f"{cam_name}.txt")
        ref = gray(d / "img" / cam_name / f"{images[0]}.jpg")
        factor = full.width_px / ref.shape[1]  # 6012 / 1200 = 5.01: calibration and targets are full-res
        cam = full.scaled(1.0 / factor)
        t0 = _targets(d / "targets" / f"{images[0]}.csv", factor)
        stable = belvedere_mask(cam_name, ref.shape, list(t0.values()))
        held = "stable mask, targets held out"
        configs: list[tuple[str, str, np.ndarray | None, StabiliseParams | None, tuple[str, ...]]] = [
            ("whole frame", "defaults", None, None, ("rotation",)),
            ("whole frame", "max_features=8000", None, BELVEDERE_PARAMS, ("rotation",)),
            (held, "defaults", stable, None, ("rotation",)),
            (held, "max_features=8000", stable, BELVEDERE_PARAMS, MODELS),
        ]
        for e, name in enumerate(images[1:], start=1):
            img = gray(d / "img" / cam_name / f"{name}.jpg")
            tk = _targets(d / "targets" / f"{name}.csv", factor)
            labels = sorted(set(t0) & set(tk))  # F11 is missing in cam1 epochs 1..3
            before = np.array([tk[k] for k in labels])
            ref_pos = np.array([t0[k] for k in labels])
            off_before = _offsets(before, ref_pos)
            common = {"camera": cam_name, "epoch": e, "image": name, "targets": labels,
                      "target_offset_before_px": off_before["px"], "target_shift_before_px": off_before["vec_px"],
                      "target_rms_before_px": off_before["rms_px"]}
            # noise floor of the check (fitted ON the targets, so not a test of the method): the best single
            # rotation taking this epoch's target positions onto epoch 0's; what is left is target measurement
            # error (and any real target motion), which no rotation can remove
            r_t = kabsch(_bearings(cam, before), _bearings(cam, ref_pos))
            h_t = cam.k_matrix @ r_t @ np.linalg.inv(cam.k_matrix)
            floor = _offsets(_apply_to_points(h_t / h_t[2, 2], cam, before), ref_pos)
            rows.append({**common, "case": f"belvedere {cam_name} epoch {e} vs 0", "mask": "targets themselves",
                         "params": "-", "model": "rotation fitted to the targets (noise floor)", "verdict": "-",
                         "reason": "", "inliers": len(labels), "matches": len(labels), "residual_px": None,
                         "coverage": None, "rotation_deg": list(rotation_to_opk_deg(r_t)), "focal_scale": 0.0,
                         "seconds": 0.0, "target_offset_after_px": floor["px"],
                         "target_shift_after_px": floor["vec_px"], "target_rms_after_px": floor["rms_px"]})
            for where, pname, mask, params, models in configs:
                for model in models:
                    res, sec = timed(runs, ref, img, cam, model, mask, params)
                    row = {**base_row(res, sec), **common, "case": f"belvedere {cam_name} epoch {e} vs 0",
                           "mask": where, "params": pname}
                    if res.verdict == "ok":
                        after = _offsets(_apply_to_points(res.homography, cam, before), ref_pos)
                        row.update({"target_offset_after_px": after["px"], "target_shift_after_px": after["vec_px"],
                                    "target_rms_after_px": after["rms_px"]})
                    else:
                        row.update({"target_offset_after_px": None, "target_rms_after_px": None})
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


SECTIONS = {"graf": graf, "leuven": leuven, "belvedere": belvedere}


def _section(row: dict[str, Any]) -> str:
    return next(name for name in SECTIONS if row["case"].startswith(name))


def _verdict(r: dict[str, Any]) -> str:
    return r["verdict"] if not r["reason"] else f"{r['verdict']}: {r['reason']}"


TOL_PX = 0.05  # RMS changes smaller than this are reported as "no change"


def _effect(before: float, after: float | None) -> str:
    if after is None:
        return "not corrected (rejected)"
    if after < before - TOL_PX:
        return "closer"
    if after > before + TOL_PX:
        return "farther"
    return "no change"


def belvedere_lines(rows: list[dict[str, Any]]) -> list[str]:
    cfg = json.loads(BELVEDERE_MASKS.read_text())
    main_rows = [r for r in rows if r["mask"] == "stable mask, targets held out"
                 and r["params"] == "max_features=8000" and r["model"] == "rotation"]
    floors = {(r["camera"], r["epoch"]): r for r in rows if r["mask"] == "targets themselves"}
    effects = [_effect(r["target_rms_before_px"], r["target_rms_after_px"]) for r in main_rows]
    lines = ["", "## icepy4d-belvedere: does the correction move the surveyed targets onto their epoch-0 positions?",
             "",
             "Images 1200 x 800 px (downscaled by 5.01 from 6012 x 4008; calibration and target coordinates are "
             "full-resolution and are scaled here, pixel centres preserved). Target offsets are the distance of a "
             "target's surveyed image position in epoch k from its epoch-0 position, before and after mapping it "
             "through the fitted correction, in 1200 x 800 px (x 5.01 for full-resolution px). F11 is missing in "
             "cam1 epochs 1-3. cam1 f = 1321.7 px, so 1 px = 0.043 deg; cam2 f = 1849.9 px, 1 px = 0.031 deg.",
             "",
             "**Mask used** (`bench/data/belvedere_masks.json`, polygons in 1200 x 800 px): "
             + "; ".join(f"{c}: {', '.join(polys)}" for c, polys in cfg["cameras"].items())
             + f", minus a disc of radius {cfg['hold_out_radius_px']} px around every target (all four, from "
             "epoch 0), so no target pixel is fitted on and every target is an independent check. Why: the "
             "polygons are the lateral-moraine flanks, the grassy mountainside and the ground in front of the "
             "terminus; they leave out the glacier (ice cliff, debris-covered tongue), snow fields (snow melts "
             "between these May epochs) and the sky. They were drawn on the epoch-0 images and checked against a "
             "dense DIS optical-flow map (epoch k vs 0, median over k): inside them the flow is a coherent "
             "0.1-0.8 px, on the glacier 1-10 px and more. The old 'mountain' boxes "
             f"{BELVEDERE_OLD_BOXES} were mostly melting snow, hence 0-12 SIFT matches and every epoch rejected.",
             "",
             "**Detector setting (bench only):** `StabiliseParams(max_features=8000)`; production default 2500 "
             "is unchanged, and so are the acceptance thresholds (min_inliers 30, min_coverage 0.25, max_residual "
             "0.8 px). With the default, cam2 epochs 1 and 3 are rejected inside the stable mask with 28 and 23 "
             "coarse inliers (< 30) out of 28 and 24 SIFT matches: the limit is the number of SIFT features kept, "
             "not the inlier threshold; 8000 features give hundreds of matches and the same rotation within "
             "~0.002 deg where both are accepted (rows below).",
             "",
             "**Noise floor:** the best single rotation fitted to the targets themselves (Kabsch on bearings; "
             "fitted ON the check points, so it is not a test of the method, only the smallest offsets any "
             "rotation can leave). What it leaves is target measurement error (and any target motion).",
             "",
             "### Summary: stable mask (targets held out), 3-DoF rotation, max_features=8000",
             "",
             "| camera / epoch | verdict | rotation deg (omega / phi / kappa) | inliers | residual px | targets | "
             "offset before px | offset after px | RMS before -> after px | floor RMS px | exact-correction RMS "
             "px | effect |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r, eff in zip(main_rows, effects, strict=True):
        fl = floors[(r["camera"], r["epoch"])]
        lines.append(
            f"| {r['camera']} e{r['epoch']} | {_verdict(r)} | {fmt(r['rotation_deg'], 4)} | {r['inliers']} | "
            f"{fmt(r['residual_px'], 3)} | {','.join(r['targets'])} | {fmt(r['target_offset_before_px'], 2)} | "
            f"{fmt(r['target_offset_after_px'], 2)} | {r['target_rms_before_px']:.2f} -> "
            f"{fmt(r['target_rms_after_px'], 2)} | {fl['target_rms_after_px']:.2f} | {_exact(fl):.2f} | {eff} |")
    n = {k: effects.count(k) for k in ("closer", "no change", "farther", "not corrected (rejected)")}
    lines += ["", f"Effect (RMS over the targets, changes under {TOL_PX} px called 'no change'): closer in "
              f"{n['closer']}, no change in {n['no change']}, farther in {n['farther']}, rejected in "
              f"{n['not corrected (rejected)']} of {len(effects)} epochs.", "",
              *belvedere_conclusion(main_rows, floors, rows), "",
              "### All configurations", "",
              "| case | mask | params | model | verdict | inliers / matches | residual px | coverage | rotation deg | "
              "offset before px | offset after px | RMS before -> after | s |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cov = "-" if r["coverage"] is None else f"{r['coverage']:.2f}"
        focal = r["model"] == "rotation-focal" and r["verdict"] == "ok"
        extra = f"; focal scale {r['focal_scale']:+.2e}" if focal else ""
        lines.append(
            f"| {r['case']} | {r['mask']} | {r['params']} | {r['model']} | {_verdict(r)} | {r['inliers']} / "
            f"{r['matches']} | {fmt(r['residual_px'], 3)} | {cov} | {fmt(r['rotation_deg'], 4)}{extra} | "
            f"{','.join(r['targets'])}: {fmt(r['target_offset_before_px'], 2)} | "
            f"{fmt(r['target_offset_after_px'], 2)} | {r['target_rms_before_px']:.2f} -> "
            f"{fmt(r['target_rms_after_px'], 2)} | {r['seconds']:.2f} |")
    return lines


def _exact(floor_row: dict[str, Any]) -> float:
    """RMS target offset an exact correction would leave: the target-fitted floor inflated for the 3 DoF it
    absorbed, sqrt(2n / (2n - 3)) for n targets (2n coordinates); a rough number (3-5 degrees of freedom)."""
    n = len(floor_row["targets"])
    return float(floor_row["target_rms_after_px"] * math.sqrt(2 * n / (2 * n - 3)))


def belvedere_conclusion(main_rows: list[dict[str, Any]], floors: dict[tuple[str, int], dict[str, Any]],
                         rows: list[dict[str, Any]]) -> list[str]:
    moved = [r for r in main_rows if r["target_rms_before_px"] > 2.0 * _exact(floors[(r["camera"], r["epoch"])])]
    helped = [r for r in moved if _effect(r["target_rms_before_px"], r["target_rms_after_px"]) == "closer"]
    worse = [r for r in main_rows if _effect(r["target_rms_before_px"], r["target_rms_after_px"]) == "farther"]
    ok = [r for r in main_rows if r["verdict"] == "ok"]
    whole = [r for r in rows if r["mask"] == "whole frame" and r["params"] == "defaults" and r["verdict"] == "ok"]
    whole_worse = [r for r in whole if _effect(r["target_rms_before_px"], r["target_rms_after_px"]) == "farther"]
    homog = [r for r in rows if r["mask"].startswith("stable") and r["model"] == "homography" and r["verdict"] == "ok"]
    h_max = max((max(r["target_offset_after_px"]) for r in homog), default=float("nan"))

    def ids(rs: list[dict[str, Any]]) -> str:
        return ", ".join(f"{r['camera']} e{r['epoch']}" for r in rs) or "none"

    after = [r["target_rms_after_px"] for r in ok]
    return [
        "**Conclusion.** "
        f"With the stable mask every epoch is accepted ({len(ok)} of {len(main_rows)}) and the correction "
        f"never moves the targets farther from their epoch-0 positions by more than {TOL_PX} px RMS "
        f"(farther: {ids(worse)}). The cameras barely rotated: the targets moved 0.09-0.66 px (0.5-3.3 "
        "full-resolution px, at most ~0.03 deg). Where they moved clearly more than target measurement "
        f"noise (RMS before > 2 x the exact-correction RMS: {ids(moved)}), the correction brings them closer "
        f"in {len(helped)} of {len(moved)} ({ids(helped)}). After correction the targets sit "
        f"{min(after):.2f}-{max(after):.2f} px RMS from their reference positions (about 0.01 deg), against "
        "0.11-0.30 px that an exact rotation would leave given the targets' own measurement noise; so the "
        "check resolves the correction only down to ~0.3 px on these 1200 x 800 images.",
        "",
        "Where it did not help: cam2 e2 did not rotate measurably (before 0.22 px RMS, at the noise level); "
        "in cam1 e2 and cam2 e3 the targets moved ~0.3 px coherently (a single rotation fitted to them leaves "
        "0.09-0.10 px), yet the rotation estimated from the stable areas differs from the target-fitted one "
        "by ~0.01 deg and removes little of it. Likely reasons, not separated here: apparent sub-pixel shifts "
        "of rock texture from sun and shadow changing over the weeks between epochs (cam2 epochs 1 and 3 are "
        "40-50 % brighter than the reference in the mask), target measurement "
        "error of ~1 full-resolution px (0.2 px here), and for cam1 F12 its position at the far left of the "
        "frame, outside the masked areas (F12 ends 0.41-0.50 px off while F2/F13 end 0.08-0.35 px off). A "
        "real check at the 0.001 deg level needs the full-resolution images and an epoch pair with a larger "
        "rotation than these.",
        "",
        f"Whole frame with the production defaults, for comparison: {len(whole_worse)} of {len(whole)} accepted "
        "epochs end farther (the glacier, moving 1-10 px, contaminates the estimate; up to 1.5 px after in "
        "cam2 e2). 8-DoF homography on the stable mask is unstable as the seed found (up to "
        f"{h_max:.2f} px off at a target, e.g. cam2 e3 omega 0.43 deg); rotation + focal is no better than "
        "3 DoF here.",
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--only", choices=sorted(SECTIONS), action="append",
                    help="run only this case (repeatable); the other cases' rows are kept from the existing report")
    args = ap.parse_args()
    run = args.only or list(SECTIONS)
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    command = "python " + " ".join(sys.argv)
    old: dict[str, Any] = {}
    if (out / "stabilise_real.json").exists() and args.only:
        old = json.loads((out / "stabilise_real.json").read_text())
    sections = dict(old.get("sections") or {})
    for r in old.get("rows", []):
        sections.setdefault(_section(r), {"date_utc": old["date_utc"], "runs": old["runs"], "command": old["command"]})
    rows = [r for r in old.get("rows", []) if _section(r) not in run]
    for name in run:
        rows += SECTIONS[name](args.runs)
        sections[name] = {"date_utc": now, "runs": args.runs, "command": command}
    order = list(SECTIONS)
    rows.sort(key=lambda r: order.index(_section(r)))  # stable: keeps each section's own order
    rep = {"date_utc": now,
           "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count(),
                       "opencv": cv2.__version__, "note": "2 cores shared with other jobs"},
           "runs": args.runs, "command": command, "sections": sections, "rows": rows}
    atomic_write_text(out / "stabilise_real.json", json.dumps(rep, indent=1))
    lines = ["# Stabilisation on real pictures: 3-DoF vs 8-DoF vs 4-DoF", "",
             f"{rep['machine']['platform']}, {rep['machine']['cpus']} CPUs (shared with other "
             f"jobs), OpenCV {cv2.__version__}. Angles omega / phi / kappa in degrees (OpenCV camera frame). "
             "Inliers count every full-resolution point (SIFT inliers plus tracked corners); matches are SIFT "
             "matches. Times are medians of the section's runs.", ""]
    lines += [f"- {k}: {v['date_utc']}, {v['runs']} runs, `{v['command']}`" for k, v in sections.items() if k in order]
    lines += ["", "## oxford-graf and leuven", "",
              "| case | model | verdict | inliers / matches | residual px | coverage | rotation deg | extra | s |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if _section(r) == "belvedere":
            continue
        extra = ""
        if "h_transfer_median_px" in r:
            extra = f"H vs true H13: median {r['h_transfer_median_px']:.2f} px, p90 {r['h_transfer_p90_px']:.2f} px"
        elif "error_deg" in r:
            extra = f"angle error {fmt(r['error_deg'], 5)}"
        if r["model"] == "rotation-focal" and r["verdict"] == "ok":
            extra += f"; focal scale {r['focal_scale']:+.2e}"
        lines.append(f"| {r['case']} | {r['model']} | {_verdict(r)} | {r['inliers']} / {r['matches']} | "
                     f"{fmt(r['residual_px'], 3)} | {r['coverage']:.2f} | {fmt(r['rotation_deg'], 4)} | {extra} | "
                     f"{r['seconds']:.2f} |")
    bel = [r for r in rows if _section(r) == "belvedere"]
    if bel:
        lines += belvedere_lines(bel)
    atomic_write_text(out / "stabilise_real.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
