"""Bench: how exactly the digital twin puts texture where its site.toml calibration and truth say.

Measured on the `saxe` scenario (full relief) and on a planar variant (relief_scale 0, fast 6 m lobe):
  rays      random pixels traced to the surface, hits projected back through site.toml + truth rotation (px)
  stereo    left hits projected into the right camera and traced there: 3D gap between the two hits (mm)
  markers   dark Gaussian blobs painted at truth-grid material points; image centroid minus the projection of
            the truth position (px). On curved ground a blob's centroid is not its centre's projection, so
            this runs on the planar variant; blobs are 1 px (sigma) along the narrow axis.
Baseline in the same run: the markers' reference (epoch 0) position projected at epoch 2, i.e. what an
error of ignoring the displacement truth would be.

Run: /work/venv/bin/python bench/twin_exactness.py [--scale 0.1]  -> bench/reports/twin_exactness.{json,md}
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared.geometry.camera import Camera, Pose, camera_from_site
from shared.geometry.rotation import small_rotation_cam
from shared.twin.config import Lobe, TwinConfig, scenario_config
from shared.twin.imaging import Marker, RenderOptions, render_image, trace_pixels
from shared.twin.products import rotation_truth, site_config, truth_arrays, truth_document
from shared.twin.scene import CAMERA_KEYS, Scene, scene_for

ROOT = Path(__file__).resolve().parents[1]
REPORTS = ROOT / "bench" / "reports"


def epoch_camera(scene: Scene, key: str, epoch: int) -> Camera:
    """Camera from the site.toml model and the truth rotation."""
    ref = camera_from_site(site_config(scene).cameras[key])
    rot = rotation_truth(scene, key, epoch)
    d = small_rotation_cam(*(math.radians(rot[a]) for a in ("omega_deg", "phi_deg", "kappa_deg")))
    return Camera(ref.model, Pose(ref.pose.centre_m, ref.pose.r_cw @ d))


def stats(values: list[float] | np.ndarray) -> dict[str, float]:
    """RMS, median and max."""
    a = np.asarray(values, float)
    return {"n": int(a.size), "rms": float(np.sqrt(np.mean(a * a))), "median": float(np.median(a)),
            "max": float(a.max())}


def rays_and_stereo(cfg: TwinConfig, epoch: int, n: int) -> dict[str, Any]:
    """Reprojection of traced rays, and left-right consistency of the hits."""
    scene = scene_for(cfg)
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {}
    cams = {k: epoch_camera(scene, k, epoch) for k in CAMERA_KEYS}
    for key in CAMERA_KEYS:
        cam = cams[key]
        uv = np.column_stack([rng.uniform(0, cam.model.width_px - 1, n), rng.uniform(0, cam.model.height_px - 1, n)])
        hits = trace_pixels(scene, key, epoch, uv[:, 0], uv[:, 1])
        xyz = scene.frame.to_world(hits.point_slope[hits.converged].astype(np.float64))
        out[f"rays_{key}_px"] = stats(np.linalg.norm(cam.project(xyz) - uv[hits.converged], axis=1))
        out[f"rays_{key}_converged"] = float(hits.converged.mean())
        if key == "left":
            uv_r = cams["right"].project(xyz)
            m = cams["right"].model
            inside = ((uv_r[:, 0] > 0) & (uv_r[:, 0] < m.width_px - 1)
                      & (uv_r[:, 1] > 0) & (uv_r[:, 1] < m.height_px - 1))
            hr = trace_pixels(scene, "right", epoch, uv_r[inside, 0], uv_r[inside, 1])
            gap = np.linalg.norm(scene.frame.to_world(hr.point_slope.astype(np.float64)) - xyz[inside], axis=1)
            out["stereo_gap_mm_median"] = float(np.median(gap) * 1000)
            out["stereo_same_point_fraction"] = float(np.mean(gap < 5e-3))
    return out


def markers(cfg: TwinConfig, epoch: int) -> dict[str, Any]:
    """Marker centroid minus projected truth position, per camera; and the no-displacement baseline."""
    scene = scene_for(cfg)
    arrays = truth_arrays(scene, epoch)
    ref = truth_arrays(scene, 0)
    doc = truth_document(scene, epoch)
    out: dict[str, Any] = {}
    for key in CAMERA_KEYS:
        cam = epoch_camera(scene, key, epoch)
        weight = arrays["moving_weight"]
        chosen: list[tuple[int, int]] = []
        rng = np.random.default_rng(1)
        for sel in (weight > 0.999, weight == 0):
            ii, jj = np.nonzero(sel)
            uv = cam.project(arrays["surface_world_m"][ii, jj])
            w, h = cam.model.width_px, cam.model.height_px
            ok = (uv[:, 0] > 14) & (uv[:, 0] < w - 14) & (uv[:, 1] > 14) & (uv[:, 1] < h - 14)
            count = len(chosen) + 8
            for k in rng.permutation(np.flatnonzero(ok)):
                i, j = int(ii[k]), int(jj[k])
                u, v = arrays["u_m"], arrays["v_m"]
                if all(math.hypot(u[j] - u[b], v[i] - v[a]) > 30 for a, b in chosen):
                    chosen.append((i, j))
                if len(chosen) == count:
                    break
        mks = []
        for i, j in chosen:
            xyz = arrays["surface_world_m"][i, j]
            jac = [np.linalg.norm(cam.project((xyz + scene.frame.axes[a])[None])[0] - cam.project(xyz[None])[0])
                   for a in (0, 1)]
            mks.append(Marker(float(arrays["u_m"][j]), float(arrays["v_m"][i]), float(1.0 / min(jac))))
        img = render_image(scene, key, epoch, RenderOptions(texture=False, shading=False, noise=False, weather=False,
                                                            targets=False, markers=tuple(mks), keep_linear=True))
        assert img.linear is not None
        gray = img.linear.mean(axis=2)
        bg = 0.4 * doc["exposure_gain"][key]
        errs, base = [], []
        for i, j in chosen:
            p = cam.project(arrays["surface_world_m"][i, j][None])[0]
            x0, y0 = round(p[0]) - 12, round(p[1]) - 12
            win = np.clip(1.0 - gray[y0:y0 + 25, x0:x0 + 25] / bg, 0.0, None)
            ys, xs = np.mgrid[y0:y0 + 25, x0:x0 + 25]
            c = np.array([(win * xs).sum() / win.sum(), (win * ys).sum() / win.sum()])
            errs.append(float(np.linalg.norm(c - p)))
            if weight[i, j] > 0.999:
                base.append(float(np.linalg.norm(c - cam.project(ref["surface_world_m"][i, j][None])[0])))
        out[key] = {"centroid_error_px": stats(errs), "ignoring_displacement_px": stats(base)}
    return out


def main() -> None:
    """Measure and write the report."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scale", type=float, default=0.1)
    args = parser.parse_args()
    saxe = scenario_config("saxe", seed=1, epochs=3, scale=args.scale)
    planar = scenario_config("saxe", seed=11, epochs=3, scale=args.scale)
    planar.relief_scale = 0.0
    planar.lobes = [Lobe(total_m=6.0)]
    t0 = time.perf_counter()
    rep = {"bench": "twin_exactness", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "scale": args.scale, "epoch": 2,
           "saxe_rays": rays_and_stereo(saxe, 2, 5000), "planar_markers": markers(planar, 2)}
    rep["seconds"] = round(time.perf_counter() - t0, 1)
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / "twin_exactness.json").write_text(json.dumps(rep, indent=2) + "\n")
    r, m = rep["saxe_rays"], rep["planar_markers"]
    lines = ["# Digital twin: exactness of the rendered geometry", "",
             f"{rep['date_utc']}, scale {args.scale}, epoch 2 (box rotations and displacement applied).", "",
             "| check | left | right |", "|---|---|---|",
             f"| saxe: traced rays reprojected, RMS / max (px) | {r['rays_left_px']['rms']:.1e} / "
             f"{r['rays_left_px']['max']:.1e} | {r['rays_right_px']['rms']:.1e} / {r['rays_right_px']['max']:.1e} |",
             f"| saxe: rays converged | {r['rays_left_converged']:.4f} | {r['rays_right_converged']:.4f} |",
             f"| planar: marker centroid - projected truth, RMS / max (px) | "
             f"{m['left']['centroid_error_px']['rms']:.4f} / {m['left']['centroid_error_px']['max']:.4f} | "
             f"{m['right']['centroid_error_px']['rms']:.4f} / {m['right']['centroid_error_px']['max']:.4f} |",
             f"| baseline: moving markers vs their epoch-0 position (px, median) | "
             f"{m['left']['ignoring_displacement_px']['median']:.2f} | "
             f"{m['right']['ignoring_displacement_px']['median']:.2f} |", "",
             f"Left hits re-traced from the right camera: median 3D gap {r['stereo_gap_mm_median']:.3f} mm; "
             f"{100 * r['stereo_same_point_fraction']:.1f} % within 5 mm (the rest is ground the right camera "
             "cannot see).", "", "Requirement (issue 3): < 0.05 px."]
    (REPORTS / "twin_exactness.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
