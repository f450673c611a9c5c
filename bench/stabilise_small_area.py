"""Benchmark: stabilisation on real fixed cameras with a small stable area (issue #29 part 4), before / after.

Data: ../shared/data/icepy4d-belvedere (see its SOURCE.txt; override with SLOPEWATCH_SHARED_DATA), two fixed
Canon cameras on the Belvedere glacier, epochs 1..3 against epoch 0 (1200 x 800 px). Masks from
bench/data/belvedere_masks.json minus a 40 px disc around every surveyed target (held out as checks):
  cam1 "upper only": just the moraine and mountainside in the upper right (22 % of the frame), the issue's case
       (stable rock in the upper third, glacier and snow changing below);
  cam2 "stable mask": all of cam2's polygons (the case where the default 2500 features gave 23-28 inliers).
Each epoch is run as taken and also turned by a known 0.3 deg rotation (so a wrong correction shows: the targets
then sit ~5 px from their epoch-0 positions), at the default detection size (1600 px: scale 1 on these frames) and
at 400 px (scale 1/3, like a 12 MP frame at 1600 px), with the code before #29 (image features from the whole
frame, coarse level only: `StabiliseParams(max_rotation_deg=None, finer_levels=0)`) and after (the defaults).
Writes bench/reports/stabilise_small_area.json and .md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_common import SHARED_DATA  # noqa: E402

from server.pipeline.stabilise import Stabilisation, StabiliseParams, focal_camera, stabilise  # noqa: E402
from shared.fsutil import atomic_write_text  # noqa: E402
from shared.geometry.camera import CameraModel  # noqa: E402
from shared.geometry.rotation import small_rotation_cam  # noqa: E402

DATA = SHARED_DATA
MASKS = ROOT / "bench" / "data" / "belvedere_masks.json"
IMAGES = {"cam1": ["IMG_2637", "IMG_2658", "IMG_2671", "IMG_2687"],
          "cam2": ["IMG_1112", "IMG_1133", "IMG_1146", "IMG_1162"]}
POLYGONS = {"cam1": ("upper only", ["moraine_and_mountainside"]), "cam2": ("stable mask", None)}
TURN_DEG = (0.3, -0.18, 0.12)
CODES = {"before #29": StabiliseParams(max_rotation_deg=None, finer_levels=0), "after": StabiliseParams()}
FULL_RES = 6012 / 1200  # full-resolution px per px of these images


def gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"cannot read {path} (set SLOPEWATCH_SHARED_DATA to the shared data folder)")
    return np.asarray(img, np.uint8)


def camera_txt(path: Path) -> CameraModel:
    v = [float(x) for x in path.read_text().split()]
    k = np.array(v[2:11]).reshape(3, 3)
    return CameraModel(int(v[0]), int(v[1]), k[0, 0], k[1, 1], k[0, 2], k[1, 2], v[11], v[12], v[13], v[14], v[15])


def targets(path: Path, factor: float) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines()[1:]:
        lab, x, y = line.split(",")
        out[lab] = (np.array([float(x), float(y)]) + 0.5) / factor - 0.5
    return out


def mask_for(cam_name: str, shape: tuple[int, int], holes: list[np.ndarray]) -> np.ndarray:
    cfg = json.loads(MASKS.read_text())
    names = POLYGONS[cam_name][1] or list(cfg["cameras"][cam_name])
    m = np.zeros(shape, np.uint8)
    for name in names:
        cv2.fillPoly(m, [np.array(cfg["cameras"][cam_name][name], np.int32)], 255)
    for uv in holes:
        cv2.circle(m, (round(float(uv[0])), round(float(uv[1]))), int(cfg["hold_out_radius_px"]), 0, -1)
    return m


def turned(img: np.ndarray, cam: CameraModel, r: np.ndarray) -> np.ndarray:
    """The picture after the camera turns by R (reference bearings b = R b_img), lens distortion included."""
    h, w = img.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xy = cam.pixels_to_normalised(np.stack([u.ravel(), v.ravel()], axis=-1))
    b = np.column_stack([xy, np.ones(len(xy))]) @ r.T
    src = cam.normalised_to_pixels(b[:, :2] / b[:, 2:3]).astype(np.float32)
    out = cv2.remap(img, src[:, 0].reshape(h, w), src[:, 1].reshape(h, w), cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_REFLECT)
    return np.asarray(out, np.uint8)


def turn_points(uv: np.ndarray, cam: CameraModel, r: np.ndarray) -> np.ndarray:
    xy = cam.pixels_to_normalised(uv)
    b = np.column_stack([xy, np.ones(len(xy))]) @ r
    return cam.normalised_to_pixels(b[:, :2] / b[:, 2:3])


def corrected(res: Stabilisation, cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    und = cam.normalised_to_pixels(cam.pixels_to_normalised(uv), distort=False)
    m = cv2.perspectiveTransform(und.reshape(-1, 1, 2), res.homography).reshape(-1, 2)
    return cam.normalised_to_pixels(np.column_stack([(m[:, 0] - cam.cx_px) / cam.fx_px,
                                                     (m[:, 1] - cam.cy_px) / cam.fy_px]))


def run_all() -> list[dict[str, Any]]:
    d = DATA / "icepy4d-belvedere" / "assets"
    rows = []
    for cam_name, images in IMAGES.items():
        full = camera_txt(d / "calib" / f"{cam_name}.txt")
        ref = gray(d / "img" / cam_name / f"{images[0]}.jpg")
        factor = full.width_px / ref.shape[1]
        cam = full.scaled(1.0 / factor)
        t0 = targets(d / "targets" / f"{images[0]}.csv", factor)
        mask = mask_for(cam_name, ref.shape, list(t0.values()))
        for e, name in enumerate(images[1:], start=1):
            raw = gray(d / "img" / cam_name / f"{name}.jpg")
            tk = targets(d / "targets" / f"{name}.csv", factor)
            labels = sorted(set(t0) & set(tk))
            goal = np.array([t0[k] for k in labels])
            for turn in (False, True):
                r = small_rotation_cam(*(math.radians(a) for a in TURN_DEG)) if turn else np.eye(3)
                img = turned(raw, cam, r) if turn else raw
                uv = turn_points(np.array([tk[k] for k in labels]), cam, r)
                before = np.linalg.norm(uv - goal, axis=1)
                for detect in (1600, 400):
                    for code, base in CODES.items():
                        params = StabiliseParams(**{**base.__dict__, "max_detect_px": detect})
                        t = time.perf_counter()
                        res = stabilise(ref, img, cam, mask, "rotation", rng=0, params=params)
                        sec = time.perf_counter() - t
                        after = (np.linalg.norm(corrected(res, cam, uv) - goal, axis=1)
                                 if res.verdict == "ok" else None)
                        rows.append({
                            "camera": cam_name, "mask": POLYGONS[cam_name][0],
                            "mask_fraction": float((mask > 0).mean()),
                            "epoch": e, "turned_deg": list(TURN_DEG) if turn else None, "max_detect_px": detect,
                            "code": code, "verdict": res.verdict, "reason": res.reason, "inliers": res.inliers,
                            "matches": res.matches,
                            "residual_px": res.residual_px if math.isfinite(res.residual_px) else None,
                            "coverage": res.coverage,
                            "detect_scale": res.detect_scale, "detect_scales_tried": list(res.detect_scales_tried),
                            "coarse_inliers_tried": list(res.coarse_inliers_tried), "targets": labels,
                            "target_offset_before_px": before.tolist(),
                            "target_offset_after_px": None if after is None else after.tolist(), "seconds": sec})
                        print(cam_name, e, turn, detect, code, res.verdict, res.inliers,
                              res.coarse_inliers_tried or res.matches, None if after is None else round(after.max(), 2),
                              f"{sec:.2f}s", flush=True)
    return rows


def fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def report(rows: list[dict[str, Any]], command: str, now: str) -> list[str]:
    lines = ["# Stabilisation with a small stable area on real fixed cameras (issue #29 part 4): before / after", "",
             f"{now}, `{command}`, {platform.platform()}, {os.cpu_count()} CPUs shared with other jobs, OpenCV "
             f"{cv2.__version__}. One run per row; times are wall seconds of `stabilise()` on a loaded machine.", "",
             *__doc__.splitlines()[2:12], "",
             "Target offsets: distance of each surveyed target (never fitted on) of epoch k, turned or not, from its "
             f"epoch-0 position, before and after the correction, px of the 1200 x 800 frames (x {FULL_RES:.2f} for "
             "full-resolution px). Without the turn the cameras drifted only 0.1-0.7 px, so those rows show whether "
             "an epoch is accepted; the turned rows show whether an accepted correction is right.", "",
             "## Summary", "",
             "| camera, mask | detection px | turned | code | accepted | worst target after px (full-res px) |",
             "|---|---|---|---|---|---|"]
    keys = sorted({(r["camera"], r["max_detect_px"], r["turned_deg"] is not None, r["code"]) for r in rows},
                  key=lambda k: (k[0], -k[1], k[2], k[3] != "before #29"))
    for cam, det, turn, code in keys:
        sel = [r for r in rows if (r["camera"], r["max_detect_px"], r["turned_deg"] is not None, r["code"])
               == (cam, det, turn, code)]
        ok = [r for r in sel if r["verdict"] == "ok"]
        worst = max((max(r["target_offset_after_px"]) for r in ok), default=None)
        w = "-" if worst is None else f"{worst:.2f} ({worst * FULL_RES:.1f})"
        lines.append(f"| {cam}, {sel[0]['mask']} ({sel[0]['mask_fraction']:.0%}) | {det} | "
                     f"{'0.3 deg' if turn else 'no'} | {code} | {len(ok)} / {len(sel)} | {w} |")
    acc = [r for r in rows if r["verdict"] == "ok"]
    wrong = [r for r in acc if max(r["target_offset_after_px"]) * FULL_RES > 3.0]
    lines += ["", f"Accepted corrections off by more than 3 full-resolution px at a target: {len(wrong)} of "
              f"{len(acc)} accepted (worst {max(max(r['target_offset_after_px']) for r in acc) * FULL_RES:.1f} px; "
              "the targets themselves are measured to ~1 full-resolution px and drift up to ~3 px between epochs).",
              "", "## All rows", "",
              "| camera | epoch | turned | detection px | code | verdict | scales tried: coarse inliers | inliers / "
              "matches | residual px | targets before -> after px | s |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        tried = ", ".join(f"{s:.2f}: {n}" for s, n in zip(r["detect_scales_tried"], r["coarse_inliers_tried"],
                                                          strict=True)) or f"{r['detect_scale']:.2f}"
        after = "-" if r["target_offset_after_px"] is None else " / ".join(
            f"{v:.2f}" for v in r["target_offset_after_px"])
        verdict = r["verdict"] if not r["reason"] else f"{r['verdict']}: {r['reason']}"
        lines.append(f"| {r['camera']} | {r['epoch']} | {'yes' if r['turned_deg'] else 'no'} | {r['max_detect_px']} | "
                     f"{r['code']} | {verdict} | {tried} | {r['inliers']} / {r['matches']} | {fmt(r['residual_px'])} | "
                     f"{' / '.join(f'{v:.2f}' for v in r['target_offset_before_px'])} -> {after} | "
                     f"{r['seconds']:.2f} |")
    return lines


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    r = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (4, 16, 64):
        n = r.standard_normal((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC) * s**0.5
    out: np.ndarray = np.clip(128 + 40 * (img - img.mean()) / img.std(), 0, 255).astype(np.uint8)
    return out


def refusal_child() -> None:
    """In a fresh process: a 12 MP pair that does not match, stable area the upper third; prints JSON."""
    h, w = 3000, 4000
    a, b = _texture(h, w, 1), _texture(h, w, 2)
    mask = np.zeros((h, w), np.uint8)
    mask[: h // 3] = 255
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = time.perf_counter()
    res = stabilise(a, b, focal_camera(w, h, 6000.0), mask)
    print(json.dumps({"verdict": res.verdict, "reason": res.reason, "scales": list(res.detect_scales_tried),
                      "seconds": time.perf_counter() - t, "baseline_mb": base,
                      "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def refusal_cost() -> dict[str, Any]:
    out = subprocess.run([sys.executable, __file__, "--refusal-child"], capture_output=True, text=True, check=True)
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refusal-child", action="store_true", help=argparse.SUPPRESS)
    if ap.parse_args().refusal_child:
        refusal_child()
        return 0
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    command = "python " + " ".join(sys.argv)
    rows = run_all()
    cost = refusal_cost()
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    machine = {"platform": platform.platform(), "cpus": os.cpu_count(), "opencv": cv2.__version__}
    rep = {"date_utc": now, "command": command, "machine": machine, "rows": rows, "refusal_12mp": cost}
    atomic_write_text(out / "stabilise_small_area.json", json.dumps(rep, indent=1))
    lines = report(rows, command, now)
    lines[lines.index("## All rows"):lines.index("## All rows")] = [
        "## Cost of a refusal at 12 MP", "",
        "A 4000 x 3000 px pair that does not match (two different random textures), stable area the upper third: "
        f"every level is tried ({', '.join(f'{v:.2f}' for v in cost['scales'])}), then refused in "
        f"{cost['seconds']:.1f} s on this loaded machine; peak memory {cost['peak_mb']:.0f} MB for the process "
        f"({cost['baseline_mb']:.0f} MB before, the images included). Finer levels larger than the coarse one are "
        "searched in tiles: OpenCV's SIFT needs ~250 bytes per pixel (440 MB for a 1.7 MP level, 960 MB for 4 MP "
        "in one piece).", ""]
    atomic_write_text(out / "stabilise_small_area.md", "\n".join(lines) + "\n")
    print("\n".join(lines[:30]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
