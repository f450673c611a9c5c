"""Render one picture of the twin: ray-trace every pixel, sample the material texture, light, weather, sensor.

Texture is looked up at the *material* point of each pixel's surface hit (the reference (u, v) of the
ground that is there at this epoch), so texture moves with the ground and the displacement truth is exact.
Radiance = albedo(m) * detail(m) * irradiance(m, sun), with detail from two periodic band-limited tiles
(0.02 m and 0.08 m texels, below one ground pixel at full resolution), all low-pass filtered to the pixel
footprint of the render scale. Fog blends towards a haze colour with exp(-range / visibility); snow
replaces the albedo with near-uniform white. Then exposure gain, sRGB tone curve, sensor noise, 8 bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.twin.fields import F32, F64, GridField
from shared.twin.raytrace import MIN_STRIDE, Hits, coarse_depth, intersect_pixels, nearest_depth
from shared.twin.scene import CAMERA_KEYS, Scene, _rng

BAND_PIXELS = 1 << 19
SUN_DISC_DEG = 0.53  # the sun's apparent diameter: the penumbra of a cast shadow
HAZE_LINEAR = np.array([0.78, 0.80, 0.83], np.float32)


@dataclass(frozen=True)
class Marker:
    """A dark Gaussian blob painted on the ground at material point (u, v) (for exactness tests)."""

    u_m: float
    v_m: float
    sigma_m: float
    depth: float = 0.8


@dataclass(frozen=True)
class RenderOptions:
    """Switches for tests and special renders (the defaults are the product's pictures)."""

    texture: bool = True
    shading: bool = True
    noise: bool = True
    weather: bool = True
    targets: bool = True
    markers: tuple[Marker, ...] = ()
    keep_linear: bool = False


@dataclass
class RenderedImage:
    """One rendered picture (RGB, 8 bit) and what the renderer knows about it."""

    rgb: NDArray[np.uint8]
    range_m: F32
    converged_fraction: float
    info: dict[str, object] = field(default_factory=dict)
    linear: F32 | None = None


def footprint_m(scene: Scene) -> float:
    """Typical ground size of one pixel at this render scale (range / focal length, times obliquity)."""
    cam = scene.cameras["left"]
    return 1.4 * scene.config.distance_m / cam.model.fx_px


def _blurred(img: F32, sigma_cells: float, wrap: bool) -> F32:
    if sigma_cells < 0.3:
        return img
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REFLECT
    if wrap:  # GaussianBlur has no wrap border: pad by hand
        pad = math.ceil(3 * sigma_cells) + 1
        padded = np.pad(img, pad, mode="wrap")
        blurred = cv2.GaussianBlur(padded, (0, 0), sigma_cells)[pad:-pad, pad:-pad]
        return np.ascontiguousarray(blurred, dtype=np.float32)
    return np.asarray(cv2.GaussianBlur(img, (0, 0), sigma_cells, borderType=border), dtype=np.float32)


def _tiles(scene: Scene) -> tuple[F32, F32]:
    key = "_tiles_blurred"
    cached: tuple[F32, F32] | None = scene.__dict__.get(key)
    if cached is None:
        fp = footprint_m(scene)
        cached = (_blurred(scene.medium_tile, 0.5 * fp / 0.08, True),
                  _blurred(scene.fine_tile, 0.5 * fp / 0.02, True))
        scene.__dict__[key] = cached
    return cached


def sun_lit_fraction(height: GridField, sun_slope: F64, disc_deg: float = SUN_DISC_DEG) -> F32:
    """Share of the sun's disc above the local horizon towards the sun, per height-grid sample (0 = shadow).

    sun_slope is the unit direction to the sun in slope-frame components. The horizon angle towards the sun
    is the largest elevation (above the slope plane's sun direction) of the relief seen along the sun's
    azimuth in the plane, marched in steps growing from one cell (4 % of the distance beyond 25 cells) to the
    reach of the relief's range, each step on the heights max-filtered over its length (so no ridge thinner
    than a step is skipped; the horizon is at most half a step high laterally); the result ramps linearly
    across the disc (a penumbra that widens with the distance of the occluder).
    """
    h = np.ascontiguousarray(height.values, dtype=np.float32)
    horiz = float(math.hypot(sun_slope[0], sun_slope[1]))
    ny, nx = h.shape
    if horiz < 1e-6:  # the sun on the slope normal: nothing casts a shadow
        return np.ones((ny, nx), np.float32)
    beta = math.atan2(float(sun_slope[2]), horiz)  # the sun's elevation above the slope plane
    eu, ev = float(sun_slope[0]) / horiz, float(sun_slope[1]) / horiz
    span = float(h.max() - h.min())
    tan_max = np.full((ny, nx), -np.inf, np.float32)
    reach_m = span / max(math.tan(beta), 0.02) if beta > 0 else span / 0.02
    dilated: dict[int, F32] = {0: h}  # heights max-filtered over +-r cells: steps > 1 cell skip no thin ridge
    dist = height.cell_m
    while dist <= reach_m:
        step_m = max(dist + height.cell_m, dist * 1.04) - dist
        r = 0  # consecutive samples one cell apart miss nothing; s cells apart, a +-(s - 1) / 2 filter
        while r < 0.5 * (step_m / height.cell_m - 1.0) - 1e-6:
            r = max(1, 2 * r)
        if r not in dilated:
            dilated[r] = np.asarray(cv2.dilate(h, np.ones((2 * r + 1, 2 * r + 1), np.uint8)), np.float32)
        shift = np.array([[1.0, 0.0, eu * dist / height.cell_m], [0.0, 1.0, ev * dist / height.cell_m]], np.float32)
        ahead = cv2.warpAffine(dilated[r], shift, (nx, ny), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=-1e6)
        np.maximum(tan_max, (ahead - h) / np.float32(dist), out=tan_max)
        dist += step_m
    horizon = np.arctan(tan_max)
    disc = math.radians(disc_deg)
    return np.asarray(np.clip((beta - horizon) / disc + 0.5, 0.0, 1.0), dtype=np.float32)


def _irradiance(scene: Scene, sun_az_deg: float, sun_el_deg: float) -> F32:
    """Sun + sky irradiance on the reference surface grid (relative units); relief shadows if configured."""
    h = scene.height.values
    gv, gu = np.gradient(h, scene.height.cell_m)
    n_slope = np.stack([-gu, -gv, np.ones_like(h)], axis=-1)
    n_slope /= np.linalg.norm(n_slope, axis=-1, keepdims=True)
    n_world = (n_slope @ scene.frame.axes.astype(np.float32)).astype(np.float32)
    az, el = math.radians(sun_az_deg), math.radians(sun_el_deg)
    sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)], np.float32)
    direct = np.clip(n_world @ sun, 0.0, None)
    if scene.config.cast_shadows:
        direct *= sun_lit_fraction(scene.height, scene.frame.axes @ sun.astype(np.float64))
    sky = 0.5 + 0.5 * n_world[..., 2]
    return np.asarray(0.95 * direct + 0.35 * sky, dtype=np.float32)


def epoch_radiance(scene: Scene, index: int, options: RenderOptions) -> tuple[GridField, GridField | None]:
    """Albedo times irradiance, and the irradiance, on the height grid for one epoch (cached)."""
    cache: dict[tuple[int, bool, bool, bool], tuple[GridField, GridField | None]] = scene.__dict__.setdefault(
        "_radiance", {})
    key = (index, options.texture, options.shading, options.weather)
    if key in cache:
        return cache[key]
    state = scene.epoch(index)
    cfg = scene.config
    if options.texture:
        albedo = scene.albedo.values.copy()
        if cfg.vegetation_change > 0 and index > 0:
            rng = _rng(cfg, 51, index)
            a, b, c = rng.standard_normal(3)
            veg = 1.0 + cfg.vegetation_change * (0.5 * a + b * scene.vegetation[0] + c * scene.vegetation[1])
            albedo *= (1.0 + (veg - 1.0) * scene.grass.values)[..., None]
    else:
        albedo = np.full(scene.albedo.values.shape, 0.4, np.float32)
    if options.weather and state.weather == "snow":
        albedo = np.full(albedo.shape, 0.86, np.float32) * np.array([1.0, 1.0, 1.03], np.float32)
    irr = _irradiance(scene, state.sun_azimuth_deg, state.sun_elevation_deg) if options.shading else None
    rad = albedo if irr is None else albedo * irr[..., None]
    sigma = 0.5 * footprint_m(scene) / scene.height.cell_m
    rad = _blurred(np.ascontiguousarray(rad, dtype=np.float32), sigma, False)
    g = scene.height
    irr_field = None if irr is None else GridField(g.u0_m, g.v0_m, g.cell_m, irr)
    cache[key] = (GridField(g.u0_m, g.v0_m, g.cell_m, rad), irr_field)
    return cache[key]


def _remap(img: F32, mx: F32, my: F32, wrap: bool) -> F32:
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    return np.asarray(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=border), dtype=np.float32)


def _tile_coords(mu: F32, mv: F32, cell: float, n: int, angle_deg: float) -> tuple[F32, F32]:
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    x = (mu * np.float32(c) - mv * np.float32(s)) * np.float32(1.0 / cell)
    y = (mu * np.float32(s) + mv * np.float32(c)) * np.float32(1.0 / cell)
    return np.mod(x, np.float32(n)).astype(np.float32), np.mod(y, np.float32(n)).astype(np.float32)


def _targets_value(scene: Scene, mu: F32, mv: F32, fp: float) -> tuple[F32, F32] | None:
    """Painted control targets (0.9 m white square, black disc): (albedo, coverage weight), or None."""
    albedo: F32 | None = None
    weight = np.zeros(mu.shape, np.float32)
    edge = max(fp, 0.01)
    for tg in scene.targets:
        near = (np.abs(mu - tg.u_m) < 0.5 + edge) & (np.abs(mv - tg.v_m) < 0.5 + edge)
        if not near.any():
            continue
        if albedo is None:
            albedo = np.zeros(mu.shape, np.float32)
        du, dv = mu[near] - tg.u_m, mv[near] - tg.v_m
        r = np.sqrt(du * du + dv * dv)
        outside_disc = np.clip((r - tg.radius_m) / edge + 0.5, 0.0, 1.0)
        square = np.clip((0.45 - np.maximum(np.abs(du), np.abs(dv))) / edge + 0.5, 0.0, 1.0)
        albedo[near] = 0.03 + 0.82 * outside_disc
        weight[near] = square
    return None if albedo is None else (albedo, weight)


def prepare_epoch(scene: Scene, index: int, options: RenderOptions | None = None) -> None:
    """Fill the per-scene caches an epoch's renders share (so parallel renders do not race to build them)."""
    opts = options or RenderOptions()
    scene.displacement(index)
    epoch_radiance(scene, index, opts)
    _tiles(scene)


def render_image(scene: Scene, key: str, index: int, options: RenderOptions | None = None) -> RenderedImage:
    """Render camera `key` ('left' or 'right') at epoch `index`."""
    if key not in scene.cameras:
        raise ValueError(f"unknown camera '{key}': expected one of {', '.join(CAMERA_KEYS)}")
    opts = options or RenderOptions()
    cfg = scene.config
    state = scene.epoch(index)
    cam = scene.camera_at(key, index)
    surface = scene.surface(index)
    axes = scene.frame.axes
    centre = scene.frame.to_slope(cam.pose.centre_m)
    stride = max(MIN_STRIDE, round(8 * cfg.scale))
    coarse, rows, cols = coarse_depth(cam, axes, centre, surface, stride)
    radiance, irradiance = epoch_radiance(scene, index, opts)
    medium, fine = _tiles(scene)
    fp = footprint_m(scene)
    w, h = cam.model.width_px, cam.model.height_px
    linear = np.empty((h, w, 3), np.float32) if opts.keep_linear else None
    rgb8 = np.empty((h, w, 3), np.uint8)
    ranges = np.empty((h, w), np.float32)
    noise_rng = _rng(cfg, 41, index, CAMERA_KEYS.index(key)) if opts.noise and cfg.noise_dn > 0 else None
    ok_count = 0
    band_rows = max(1, BAND_PIXELS // w)
    snow = opts.weather and state.weather == "snow"
    fog = opts.weather and state.weather == "fog"
    gain = np.float32(state.gain[key])
    for r0 in range(0, h, band_rows):
        r = np.arange(r0, min(h, r0 + band_rows))
        vv, uu = np.meshgrid(r.astype(np.float32), np.arange(w, dtype=np.float32), indexing="ij")
        t_near, t_far = nearest_depth(coarse, rows, cols, r, w)
        hits = intersect_pixels(cam, axes, centre, surface, uu.ravel(), vv.ravel(), t_near.ravel(), t_far.ravel())
        ok_count += int(hits.converged.sum())
        mu, mv = hits.material_u, hits.material_v
        shape2 = (len(r), w)
        mx = ((mu - np.float32(radiance.u0_m)) * np.float32(1.0 / radiance.cell_m)).astype(np.float32)
        my = ((mv - np.float32(radiance.v0_m)) * np.float32(1.0 / radiance.cell_m)).astype(np.float32)
        rgb = _remap(radiance.values, mx.reshape(shape2), my.reshape(shape2), False).reshape(-1, 3)
        if opts.texture:
            amp_m, amp_f = (0.01, 0.005) if snow else cfg.detail_contrast
            tx, ty = _tile_coords(mu, mv, 0.08, medium.shape[0], 17.0)
            lum = 1.0 + np.float32(amp_m) * _remap(medium, tx.reshape(shape2), ty.reshape(shape2), True).ravel()
            tx, ty = _tile_coords(mu, mv, 0.02, fine.shape[0], -29.0)
            lum *= 1.0 + np.float32(amp_f) * _remap(fine, tx.reshape(shape2), ty.reshape(shape2), True).ravel()
            rgb *= np.clip(lum, 0.2, None)[:, None]
        if opts.targets and scene.targets:
            tv = _targets_value(scene, mu, mv, fp)
            if tv is not None:
                t_alb, t_w = tv
                sel = t_w > 0
                irr_t = irradiance.sample(mu[sel], mv[sel]) if irradiance is not None else np.float32(1.0)
                wt = t_w[sel, None]
                rgb[sel] = rgb[sel] * (1.0 - wt) + wt * (t_alb[sel] * irr_t)[:, None]
        for mk in opts.markers:
            d2 = ((mu - np.float32(mk.u_m)) ** 2 + (mv - np.float32(mk.v_m)) ** 2) / np.float32(mk.sigma_m**2)
            near = d2 < 40.0
            if near.any():
                rgb[near] *= (1.0 - np.float32(mk.depth) * np.exp(-0.5 * d2[near]))[:, None]
        rgb *= gain
        if fog:
            trans = np.exp(-hits.range_m / np.float32(cfg.fog_visibility_m))[:, None]
            rgb = rgb * trans + HAZE_LINEAR * (1.0 - trans)
        if linear is not None:
            linear[r0:r0 + len(r)] = rgb.reshape(len(r), w, 3)
        ranges[r0:r0 + len(r)] = hits.range_m.reshape(len(r), w)
        # sRGB-like tone curve, sensor noise (one generator per picture, drawn band after band), 8 bits
        out = 255.0 * np.power(np.clip(rgb, 0.0, 1.0), np.float32(1.0 / 2.2))
        if noise_rng is not None:
            out += np.float32(cfg.noise_dn) * noise_rng.standard_normal(out.shape, dtype=np.float32)
        rgb8[r0:r0 + len(r)] = np.clip(np.rint(out), 0, 255).astype(np.uint8).reshape(len(r), w, 3)
    return RenderedImage(rgb8, ranges, ok_count / float(w * h),
                         {"camera": key, "epoch": index, "weather": state.weather, "gain": float(gain)},
                         linear)


def encode_jpeg(rgb: NDArray[np.uint8], quality: int) -> bytes:
    """JPEG bytes of an RGB image (baseline, 4:2:0, deterministic)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf.tobytes())


def trace_pixels(scene: Scene, key: str, index: int, u: NDArray[Any], v: NDArray[Any]) -> Hits:
    """First surface hits of the rays of pixels (u, v) of camera `key` at epoch `index` (marched, exact)."""
    cam = scene.camera_at(key, index)
    surface = scene.surface(index)
    centre = scene.frame.to_slope(cam.pose.centre_m)
    return intersect_pixels(cam, scene.frame.axes, centre, surface, np.asarray(u, np.float32).ravel(),
                            np.asarray(v, np.float32).ravel())
