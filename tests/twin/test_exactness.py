"""The twin puts texture exactly where the written calibration and truth say it is."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from shared.config import load_config
from shared.config.site import SiteConfig
from shared.geometry.camera import Camera, Pose, camera_from_site
from shared.geometry.rotation import small_rotation_cam
from shared.twin.api import load_truth, load_twin_config
from shared.twin.imaging import Marker, RenderOptions, render_image, trace_pixels
from shared.twin.scene import CAMERA_KEYS, Scene, scene_for


def epoch_camera(site: SiteConfig, doc: dict, key: str) -> Camera:
    """The camera of an epoch from site.toml (reference) and the truth rotation (R_cw_ref @ dR)."""
    ref = camera_from_site(site.cameras[key])
    rot = doc["rotations"][key]
    d = small_rotation_cam(*(math.radians(rot[a]) for a in ("omega_deg", "phi_deg", "kappa_deg")))
    return Camera(ref.model, Pose(ref.pose.centre_m, ref.pose.r_cw @ d))


class IndependentSurface:
    """Float64 scipy interpolation of the scene's definition grids (not the renderer's sampler)."""

    def __init__(self, scene: Scene, epoch: int) -> None:
        gu, gv = scene.height.axes()
        self.h0 = RegularGridInterpolator((gv, gu), scene.height.values.astype(np.float64))
        disp = scene.displacement(epoch)
        self.d = None
        if disp is not None:
            du, dv = disp.axes()
            self.d = RegularGridInterpolator((dv, du), disp.values.astype(np.float64), bounds_error=False,
                                             fill_value=0.0)

    def material_and_height(self, su: np.ndarray, sv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Solve (su, sv) = m + D_uv(m) in float64; return m and the surface height there."""
        mu, mv = su.copy(), sv.copy()
        dw = np.zeros_like(su)
        if self.d is not None:
            for _ in range(40):
                d = self.d(np.stack([mv, mu], -1))
                mu, mv = su - d[:, 0], sv - d[:, 1]
            dw = self.d(np.stack([mv, mu], -1))[:, 2]
        return mu, mv, self.h0(np.stack([mv, mu], -1)) + dw


@pytest.mark.parametrize("key", CAMERA_KEYS)
def test_pixel_rays_hit_the_true_surface_and_reproject(saxe_dir: Path, key: str) -> None:
    site = load_config(saxe_dir / "site.toml", SiteConfig)
    scene = scene_for(load_twin_config(saxe_dir))
    epoch = 2
    _, doc = load_truth(saxe_dir, epoch)
    cam = epoch_camera(site, doc, key)
    rng = np.random.default_rng(1)
    uv = np.stack([rng.uniform(0, cam.model.width_px - 1, 400), rng.uniform(0, cam.model.height_px - 1, 400)], 1)
    hits = trace_pixels(scene, key, epoch, uv[:, 0], uv[:, 1])
    assert hits.converged.mean() > 0.98
    ok = hits.converged
    s = hits.point_slope[ok].astype(np.float64)
    xyz = scene.frame.to_world(s)
    # the written calibration + truth rotation projects the hit back onto its pixel
    err = np.linalg.norm(cam.project(xyz) - uv[ok], axis=1)
    assert float(err.max()) < 0.005
    # the hit lies on the true surface, and the texture sampled there is that of the true material point
    mu, mv, w = IndependentSurface(scene, epoch).material_and_height(s[:, 0], s[:, 1])
    assert float(np.abs(s[:, 2] - w).max()) < 1e-3
    assert float(np.abs(mu - hits.material_u[ok]).max()) < 1e-3
    assert float(np.abs(mv - hits.material_v[ok]).max()) < 1e-3
    # and some of those points really moved: the check covers the moving lobe
    assert doc["max_displacement_m"] > 0.5


def test_other_camera_sees_the_same_ground(saxe_dir: Path) -> None:
    site = load_config(saxe_dir / "site.toml", SiteConfig)
    scene = scene_for(load_twin_config(saxe_dir))
    _, doc = load_truth(saxe_dir, 1)
    left, right = epoch_camera(site, doc, "left"), epoch_camera(site, doc, "right")
    rng = np.random.default_rng(2)
    uv = np.stack([rng.uniform(40, 290, 300), rng.uniform(30, 190, 300)], 1)
    hl = trace_pixels(scene, "left", 1, uv[:, 0], uv[:, 1])
    xyz = scene.frame.to_world(hl.point_slope.astype(np.float64))
    uv_r = right.project(xyz)
    inside = (uv_r[:, 0] > 0) & (uv_r[:, 0] < right.model.width_px - 1) & (uv_r[:, 1] > 0) & (
        uv_r[:, 1] < right.model.height_px - 1)
    hr = trace_pixels(scene, "right", 1, uv_r[inside, 0], uv_r[inside, 1])
    xyz_r = scene.frame.to_world(hr.point_slope.astype(np.float64))
    gap = np.linalg.norm(xyz_r - xyz[inside], axis=1)
    assert inside.sum() > 200
    assert float(np.median(gap)) < 1e-3
    assert float(np.mean(gap < 5e-3)) > 0.9  # the rest is ground hidden from the right camera
    assert float(np.abs(left.project(xyz[inside]) - uv[inside]).max()) < 0.005


def _marker_nodes(arrays: dict[str, np.ndarray], cam: Camera, moving: bool, count: int,
                  spacing_m: float) -> list[tuple[int, int]]:
    weight = arrays["moving_weight"]
    sel = weight > 0.999 if moving else weight == 0.0
    ii, jj = np.nonzero(sel)
    uv = cam.project(arrays["surface_world_m"][ii, jj])
    m = 12
    ok = (uv[:, 0] > m) & (uv[:, 0] < cam.model.width_px - m) & (uv[:, 1] > m) & (uv[:, 1] < cam.model.height_px - m)
    rng = np.random.default_rng(3)
    order = rng.permutation(np.flatnonzero(ok))
    chosen: list[tuple[int, int]] = []
    u, v = arrays["u_m"], arrays["v_m"]
    for k in order:
        i, j = int(ii[k]), int(jj[k])
        if all(math.hypot(u[j] - u[b], v[i] - v[a]) > spacing_m for a, b in chosen):
            chosen.append((i, j))
        if len(chosen) == count:
            break
    return chosen


def _centroid(gray: np.ndarray, background: float, centre: np.ndarray, half: int) -> np.ndarray:
    x0, y0 = round(centre[0]) - half, round(centre[1]) - half
    win = gray[y0:y0 + 2 * half + 1, x0:x0 + 2 * half + 1]
    dark = np.clip(1.0 - win / background, 0.0, None)
    ys, xs = np.mgrid[y0:y0 + 2 * half + 1, x0:x0 + 2 * half + 1]
    return np.array([(dark * xs).sum() / dark.sum(), (dark * ys).sum() / dark.sum()])


@pytest.mark.parametrize("key", CAMERA_KEYS)
def test_markers_land_where_the_calibration_projects_them(moving_dir: Path, key: str) -> None:
    """Dark blobs painted at truth-grid material points are found (centroid) where site.toml + truth say."""
    site = load_config(moving_dir / "site.toml", SiteConfig)
    scene = scene_for(load_twin_config(moving_dir))
    epoch = 2
    arrays, doc = load_truth(moving_dir, epoch)
    cam = epoch_camera(site, doc, key)
    nodes = _marker_nodes(arrays, cam, True, 5, 25.0) + _marker_nodes(arrays, cam, False, 5, 25.0)
    assert len(nodes) == 10
    markers = []
    for i, j in nodes:
        xyz = arrays["surface_world_m"][i, j]
        jac = [np.linalg.norm(cam.project((xyz + scene.frame.axes[a])[None])[0] - cam.project(xyz[None])[0])
               for a in (0, 1)]
        sigma_m = 1.0 / min(jac)  # >= 1 px in the image along both slope axes: sampling bias < 1e-3 px
        markers.append(Marker(float(arrays["u_m"][j]), float(arrays["v_m"][i]), sigma_m))
    opts = RenderOptions(texture=False, shading=False, noise=False, weather=False, targets=False,
                         markers=tuple(markers), keep_linear=True)
    img = render_image(scene, key, epoch, opts)
    assert img.linear is not None
    gray = img.linear.mean(axis=2)
    background = 0.4 * doc["exposure_gain"][key]
    errors = []
    for i, j in nodes:
        expected = cam.project(arrays["surface_world_m"][i, j][None])[0]
        errors.append(np.linalg.norm(_centroid(gray, background, expected, 12) - expected))
    assert max(errors) < 0.05, errors
    # the moving markers really moved: projecting their reference position misses by pixels
    ref_arrays, _ = load_truth(moving_dir, 0)
    i, j = nodes[0]
    assert np.linalg.norm(cam.project(ref_arrays["surface_world_m"][i, j][None])[0]
                          - cam.project(arrays["surface_world_m"][i, j][None])[0]) > 2.0


def _subpixel_peak(score: np.ndarray) -> np.ndarray:
    _, _, _, (x, y) = cv2.minMaxLoc(score)
    out = np.array([float(x), float(y)])
    if 0 < x < score.shape[1] - 1:
        lo, c, r = score[y, x - 1], score[y, x], score[y, x + 1]
        out[0] += 0.5 * (lo - r) / (lo - 2 * c + r)
    if 0 < y < score.shape[0] - 1:
        lo, c, r = score[y - 1, x], score[y, x], score[y + 1, x]
        out[1] += 0.5 * (lo - r) / (lo - 2 * c + r)
    return out


def test_texture_reappears_at_point_plus_displacement(moving_dir: Path) -> None:
    """Ground texture around a lobe point in epoch 1 is found in epoch 2 at point + (D2 - D1)."""
    site = load_config(moving_dir / "site.toml", SiteConfig)
    scene = scene_for(load_twin_config(moving_dir))
    a1, d1 = load_truth(moving_dir, 1)
    a2, d2 = load_truth(moving_dir, 2)
    cam1, cam2 = epoch_camera(site, d1, "left"), epoch_camera(site, d2, "left")
    opts = RenderOptions(noise=False, targets=False, keep_linear=True)
    g1 = render_image(scene, "left", 1, opts).linear
    g2 = render_image(scene, "left", 2, opts).linear
    assert g1 is not None and g2 is not None
    g1, g2 = g1.mean(axis=2), g2.mean(axis=2)
    nodes = _marker_nodes(a1, cam1, True, 12, 10.0)
    residual, naive = [], []
    for i, j in nodes:
        x1 = a1["surface_world_m"][i, j]
        x2 = x1 + (a2["displacement_world_m"][i, j] - a1["displacement_world_m"][i, j]).astype(np.float64)
        p1, p2 = cam1.project(x1[None])[0], cam2.project(x2[None])[0]
        p_static = cam2.project(x1[None])[0]
        tpl = cv2.getRectSubPix(g1, (11, 11), (float(p1[0]), float(p1[1])))
        search = cv2.getRectSubPix(g2, (21, 21), (float(p2[0]), float(p2[1])))
        peak = _subpixel_peak(cv2.matchTemplate(search, tpl, cv2.TM_CCOEFF_NORMED))
        found = p2 + (peak - 5.0)
        residual.append(np.linalg.norm(found - p2))
        naive.append(np.linalg.norm(found - p_static))
    assert len(nodes) >= 8
    assert float(np.median(residual)) < 0.1, residual
    assert float(np.median(naive)) > 2.0, naive


def test_true_displacement_follows_the_ground(moving_dir: Path) -> None:
    """true_displacement() of epoch-1 surface points equals the truth grid's D2 - D1 (and the DEM agrees)."""
    from shared.twin.products import true_displacement, true_surface_w

    scene = scene_for(load_twin_config(moving_dir))
    a1, _ = load_truth(moving_dir, 1)
    a2, _ = load_truth(moving_dir, 2)
    moving = np.argwhere(a1["moving_weight"] > 0.5)[::50]
    xyz1 = a1["surface_world_m"][moving[:, 0], moving[:, 1]]
    got = true_displacement(scene, xyz1, 1, 2)
    expected = (a2["displacement_world_m"] - a1["displacement_world_m"])[moving[:, 0], moving[:, 1]]
    assert len(moving) > 20 and np.abs(expected).max() > 1.0
    assert np.abs(got - expected).max() < 2e-3
    uu, vv = np.meshgrid(a2["u_m"], a2["v_m"])
    w = true_surface_w(scene, 2, uu[::7, ::7], vv[::7, ::7])
    assert np.abs(w - a2["dem_w_m"][::7, ::7]).max() < 1e-4
    fu, fv = np.meshgrid(a2["fine_u_m"][::13], a2["fine_v_m"][::13])
    assert np.abs(true_surface_w(scene, 2, fu, fv) - a2["fine_dem_w_m"][::13, ::13]).max() < 1e-4
    assert a2["fine_u_m"][1] - a2["fine_u_m"][0] == pytest.approx(0.25)
