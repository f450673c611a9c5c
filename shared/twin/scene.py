"""The twin scene: slope frame, two stations, relief, materials, lobes, per-epoch motion, rotations and light.

Everything is a deterministic function of the TwinConfig (numpy Generators seeded from config.seed and a
stream id), so the same config always gives the same scene. The reference surface is the bilinear height
field `height` over the slope plane (seed 000 eqs. 1-3 frame, shared.geometry.slope_frame). Material
points keep their reference (u, v) as coordinates; at epoch k a material point m sits at
P0(m) + D_k(m) with P0(m) = (u, v, h0(u, v)) and D_k the bilinear displacement grid of that epoch.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import cv2
import numpy as np

from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw, small_rotation_cam
from shared.geometry.slope_frame import SlopeFrame
from shared.twin.config import Lobe, TwinConfig
from shared.twin.fields import F32, F64, GridField, band_noise, smoothstep
from shared.twin.raytrace import Surface

CAMERA_KEYS = ("left", "right")
HEIGHT_CELL_M = 0.5
DISP_CELL_M = 1.0
RELIEF_BOUND_M = 30.0  # |h| never exceeds this times relief_scale
# linear RGB albedos of rock, scree, soil and grass: an alpine meadow slope, and grey-brown moraine debris
# (darker rock, lighter and warmer debris, pale sparse grass)
PALETTES = {
    "alpine": ((0.27, 0.265, 0.25), (0.42, 0.41, 0.39), (0.36, 0.30, 0.24), (0.14, 0.20, 0.09)),
    "moraine": ((0.19, 0.18, 0.175), (0.50, 0.46, 0.40), (0.30, 0.27, 0.22), (0.25, 0.26, 0.15)),
}


def _rng(cfg: TwinConfig, *stream: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, *stream])


@dataclass(frozen=True)
class Target:
    """A painted control target (dark disc on a white square) on stable ground."""

    id: str
    u_m: float
    v_m: float
    radius_m: float
    world_m: tuple[float, float, float]


@dataclass(frozen=True)
class EpochState:
    """What differs between epochs: time, box rotations, motion amplitudes, light and weather."""

    index: int
    time_utc: datetime
    capture_utc: dict[str, datetime]
    rotation_deg: dict[str, tuple[float, float, float]]
    lobe_amplitude_m: tuple[float, ...]
    weather: str
    sun_azimuth_deg: float
    sun_elevation_deg: float
    gain: dict[str, float]


@dataclass
class Scene:
    """A built twin scene (immutable after build; rasters are shared between renders)."""

    config: TwinConfig
    frame: SlopeFrame
    cameras: dict[str, Camera]
    height: GridField
    albedo: GridField
    grass: GridField
    lobe_units: list[GridField]
    medium_tile: F32
    fine_tile: F32
    targets: list[Target]
    vegetation: F32 = field(repr=False, default_factory=lambda: np.zeros((2, 1, 1), np.float32))
    _disp_cache: dict[int, GridField | None] = field(default_factory=dict, repr=False)

    # ---- time and epochs -------------------------------------------------------------------------
    def start_utc(self) -> datetime:
        """Nominal time of epoch 0."""
        return start_time(self.config)

    def epoch_at(self, when: datetime) -> int:
        """Index of the scheduled epoch nearest to a time (never below 0)."""
        hours = (when - self.start_utc()).total_seconds() / 3600.0
        return max(0, round(hours / self.config.interval_h))

    def epoch(self, index: int) -> EpochState:
        """The state of one epoch (works beyond config.epochs: histories extrapolate)."""
        return epoch_state(self.config, index)

    def camera_at(self, key: str, index: int) -> Camera:
        """The camera with the box rotation of an epoch applied: R_cw = R_cw_ref @ small_rotation_cam(o, p, k)."""
        cam = self.cameras[key]
        o, p, k = (math.radians(a) for a in self.epoch(index).rotation_deg[key])
        return Camera(cam.model, Pose(cam.pose.centre_m, cam.pose.r_cw @ small_rotation_cam(o, p, k)))

    def surface(self, index: int) -> Surface:
        """The ray-tracing surface of an epoch (cached)."""
        cache: dict[int, Surface] = self.__dict__.setdefault("_surface_cache", {})
        if index not in cache:
            cache[index] = Surface.of(self.height, self.displacement(index))
        return cache[index]

    def displacement(self, index: int) -> GridField | None:
        """The displacement grid of an epoch relative to epoch 0 (slope frame, metres), None if nothing moves."""
        if index not in self._disp_cache:
            amps = self.epoch(index).lobe_amplitude_m
            if not self.lobe_units or not any(a != 0.0 for a in amps):
                self._disp_cache[index] = None
            else:
                total = np.zeros_like(self.lobe_units[0].values)
                for amp, unit in zip(amps, self.lobe_units, strict=True):
                    total += np.float32(amp) * unit.values
                u0 = self.lobe_units[0]
                self._disp_cache[index] = GridField(u0.u0_m, u0.v0_m, u0.cell_m, total)
        return self._disp_cache[index]


def lobe_amplitude(lobe: Lobe, index: float, epochs: int) -> float:
    """Displacement magnitude (metres) at the lobe centre at an epoch: 0 at epoch 0, total_m at the last.

    After the last configured epoch the ground stays where it is (so a long-running demo stays valid).
    """
    if epochs <= 1 or index <= 0:
        return 0.0
    x = min(1.0, index / (epochs - 1))
    if lobe.history == "linear":
        f = x
    elif lobe.history == "accelerating":
        f = 0.3 * x + 0.7 * x**3
    else:  # creep-surge: slow creep, then a surge in the last 30 % of the series
        f = 0.25 * x / 0.7 if x <= 0.7 else 0.25 + 0.75 * ((x - 0.7) / 0.3) ** 2
    return float(lobe.total_m * f)


def lobe_shape(lobe: Lobe, u: F64, v: F64) -> F64:
    """Unit motion profile: 1 inside, cosine taper over margin_m to 0 at the ellipse (smooth margins)."""
    du, dv = u - lobe.centre_u_m, v - lobe.centre_v_m
    rho = np.sqrt((du / lobe.half_length_u_m) ** 2 + (dv / lobe.half_length_v_m) ** 2)
    inner = 1.0 - lobe.margin_m / min(lobe.half_length_u_m, lobe.half_length_v_m)
    t = np.clip((rho - inner) / max(1e-9, 1.0 - inner), 0.0, 1.0)
    return np.asarray(0.5 * (1.0 + np.cos(np.pi * t)), dtype=np.float64)


def lobe_direction(lobe: Lobe) -> F64:
    """Unit motion direction of a lobe in the slope frame (downslope = +v, plunging into the slope)."""
    a, p = math.radians(lobe.direction_deg), math.radians(lobe.plunge_deg)
    return np.array([math.sin(a) * math.cos(p), math.cos(a) * math.cos(p), -math.sin(p)])


# ---- build --------------------------------------------------------------------------------------------
def _cameras(cfg: TwinConfig, frame: SlopeFrame) -> dict[str, Camera]:
    spec = cfg.camera
    f_px = spec.focal_mm / (spec.pixel_size_um * 1e-3)
    az = math.radians(cfg.facing_azimuth_deg + cfg.view_azimuth_deg)
    towards = np.array([math.sin(az), math.cos(az), 0.0])  # from the slope centre to the stations
    right = np.cross(-towards, [0.0, 0.0, 1.0])
    centre = frame.origin_m + towards * cfg.distance_m
    out: dict[str, Camera] = {}
    for key, sign, dz, var in (("left", -1.0, 0.0, 0), ("right", 1.0, cfg.right_height_offset_m, 1)):
        pos = centre + sign * right * cfg.baseline_m / 2.0 + np.array([0.0, 0.0, cfg.camera_height_m + dz])
        ox, oy = spec.principal_offset_px
        if var:
            ox, oy = ox + 4.0, oy - 3.0
        model = CameraModel(
            spec.width_px, spec.height_px, f_px * (1.0 + 0.0015 * var), f_px * (1.0 + 0.0015 * var),
            (spec.width_px - 1) / 2.0 + ox, (spec.height_px - 1) / 2.0 + oy,
            spec.k1 * (1.0 + 0.06 * var), spec.k2 * (1.0 - 0.05 * var),
            spec.p1 * (1.0 - 2.0 * var), spec.p2 * (1.0 + 0.5 * var), spec.k3,
        ).scaled(cfg.scale)
        out[key] = Camera(model, Pose(pos, look_at_r_cw(pos, frame.origin_m)))
    return out


def _domain(cfg: TwinConfig, frame: SlopeFrame, cameras: dict[str, Camera]) -> tuple[float, float, float, float]:
    """Slope-plane box seen by both cameras (with a margin for box rotations and relief)."""
    bound = RELIEF_BOUND_M * max(cfg.relief_scale, 0.1)
    us: list[F64] = []
    vs: list[F64] = []
    for cam in cameras.values():
        m = cam.model
        pad = math.radians(0.6) * m.fx_px
        xs = np.linspace(-pad, m.width_px - 1 + pad, 41)
        ys = np.linspace(-pad, m.height_px - 1 + pad, 29)
        edge = np.concatenate([
            np.stack([xs, np.full_like(xs, ys[0])], 1), np.stack([xs, np.full_like(xs, ys[-1])], 1),
            np.stack([np.full_like(ys, xs[0]), ys], 1), np.stack([np.full_like(ys, xs[-1]), ys], 1),
        ])
        d = frame.vectors_to_slope(cam.rays(edge))
        c = frame.to_slope(cam.pose.centre_m)
        for plane in (-bound, bound):
            if np.any(d[:, 2] >= -1e-6):
                raise ValueError("a camera ray never reaches the slope plane: check distance, height, inclination")
            t = (plane - c[2]) / d[:, 2]
            us.append(c[0] + t * d[:, 0])
            vs.append(c[1] + t * d[:, 1])
    u_all, v_all = np.concatenate(us), np.concatenate(vs)
    margin = 15.0
    u0, u1 = float(u_all.min()) - margin, float(u_all.max()) + margin
    v0, v1 = float(v_all.min()) - margin, float(v_all.max()) + margin
    if (u1 - u0) > 4000.0 or (v1 - v0) > 4000.0:
        raise ValueError(f"the cameras see {u1 - u0:.0f} x {v1 - v0:.0f} m of slope plane (max 4000 m)")
    snap = 8.0
    return (math.floor(u0 / snap) * snap, math.ceil(u1 / snap) * snap,
            math.floor(v0 / snap) * snap, math.ceil(v1 / snap) * snap)


def _boulders(rng: np.random.Generator, shape: tuple[int, int], density_per_100m2: float) -> F32:
    """Smooth boulder bumps (profile (1 - d^2/r^2)^1.5) in three size classes, splatted by convolution."""
    out = np.zeros(shape, np.float32)
    n_total = int(shape[0] * shape[1] * HEIGHT_CELL_M**2 * density_per_100m2 / 100.0)
    for radius, share in ((0.9, 0.55), (1.6, 0.3), (2.6, 0.15)):
        n = int(n_total * share)
        if n == 0:
            continue
        impulses = np.zeros(shape, np.float32)
        ii = rng.integers(0, shape[0], n)
        jj = rng.integers(0, shape[1], n)
        np.add.at(impulses, (ii, jj), (radius * rng.uniform(0.3, 0.7, n)).astype(np.float32))
        half = int(np.ceil(radius / HEIGHT_CELL_M))
        y, x = np.mgrid[-half:half + 1, -half:half + 1] * HEIGHT_CELL_M
        kernel = np.clip(1.0 - (x * x + y * y) / radius**2, 0.0, None) ** 1.5
        out += cv2.filter2D(impulses, -1, kernel.astype(np.float32), borderType=cv2.BORDER_CONSTANT)
    return out


def _relief(cfg: TwinConfig, u: F64, v: F64) -> tuple[F32, F32]:
    """Reference height field (metres along Ze) and a 'rockiness' map over the grid u (1, nx) x v (ny, 1)."""
    rng = _rng(cfg, 11)
    shape = (v.shape[0], u.shape[1])
    uf, vf = u.astype(np.float32), v.astype(np.float32)
    h = 5.0 * band_noise(rng, shape, HEIGHT_CELL_M, 40.0, 600.0, 1.2)
    if cfg.roughness_m > 0:
        h += np.float32(cfg.roughness_m) * band_noise(rng, shape, HEIGHT_CELL_M, 1.5, 25.0, 1.0)
    rock = band_noise(rng, shape, HEIGHT_CELL_M, 4.0, 120.0, 1.0)
    # bedrock ledges along strike where the ground is rocky
    wobble = 6.0 * band_noise(rng, shape, HEIGHT_CELL_M, 20.0, 200.0, 1.0)
    phase = (vf + wobble) / np.float32(14.0)
    floor = np.floor(phase)
    staircase = floor + smoothstep(0.7, 0.95, (phase - floor).astype(np.float32)) - phase  # continuous
    h -= 1.6 * staircase * smoothstep(0.0, 0.8, rock)
    # gullies running down the dip with meandering axes
    for _ in range(5):
        u_axis = rng.uniform(-200.0, 200.0)
        amp, lam, ph = rng.uniform(5.0, 18.0), rng.uniform(120.0, 300.0), rng.uniform(0, 2 * np.pi)
        width, depth = rng.uniform(5.0, 12.0), rng.uniform(3.0, 7.0)
        axis = (u_axis + amp * np.sin(2 * np.pi * v / lam + ph)).astype(np.float32)
        h -= np.float32(depth) * np.exp(-(((uf - axis) / np.float32(width)) ** 2))
    # lobe morphology: head scarp (step down), bulging body and toe
    for lobe in cfg.lobes:
        head = lobe.centre_v_m - lobe.half_length_v_m * 0.85
        lat = np.exp(-(((uf - lobe.centre_u_m) / np.float32(lobe.half_length_u_m * 0.8)) ** 4))
        h -= 5.0 * lat / (1.0 + np.exp(np.clip(-(vf - np.float32(head)) / np.float32(2.0), -60.0, 60.0)))
        toe = lobe.centre_v_m + lobe.half_length_v_m * 0.9
        h += 4.0 * lat * np.exp(-(((vf - np.float32(toe)) / np.float32(18.0)) ** 2))
        h += 2.5 * lobe_shape(lobe, u, v).astype(np.float32)
    if cfg.boulders_per_100m2 > 0:
        h += _boulders(rng, shape, cfg.boulders_per_100m2)
    return np.asarray(np.float32(cfg.relief_scale) * h, dtype=np.float32), rock


def _materials(cfg: TwinConfig, u: F64, v: F64, h: F32, rock: F32) -> tuple[F32, F32]:
    """Linear RGB albedo (ny, nx, 3) and the grass weight (ny, nx) over the height grid."""
    rng = _rng(cfg, 12)
    shape = h.shape
    gy, gx = np.gradient(h, HEIGHT_CELL_M)
    steep = np.sqrt(gx * gx + gy * gy).astype(np.float32)
    moving = np.zeros(shape, np.float32)
    for lobe in cfg.lobes:
        moving = np.maximum(moving, lobe_shape(lobe, u, v).astype(np.float32))
    w_rock = smoothstep(-0.2, 0.8, rock + 0.8 * steep)
    meadow = band_noise(rng, shape, HEIGHT_CELL_M, 8.0, 150.0, 1.1)
    speckle = band_noise(rng, shape, HEIGHT_CELL_M, 1.5, 8.0, 0.8)
    w_grass = smoothstep(0.25, 0.75, meadow + 0.35 * speckle - 1.3 * steep - 2.0 * moving) * (1.0 - w_rock)
    disturbed = band_noise(rng, shape, HEIGHT_CELL_M, 2.0, 40.0, 0.9)
    w_soil = 0.9 * smoothstep(0.15, 0.7, moving) * smoothstep(-1.0, 0.8, disturbed) * (1.0 - w_grass)
    tone = 1.0 + np.float32(cfg.tone_contrast) * band_noise(rng, shape, HEIGHT_CELL_M, 1.0, 30.0, 0.8)
    rock_c, scree_c, soil_c, grass_c = (np.array(c, np.float32) for c in PALETTES[cfg.palette])
    base = scree_c + (rock_c - scree_c) * w_rock[..., None]
    base = base + (soil_c - base) * w_soil[..., None]
    base = base + (grass_c - base) * w_grass[..., None]
    albedo = np.clip(base * tone[..., None], 0.02, 0.95).astype(np.float32)
    return albedo, w_grass.astype(np.float32)


def _targets(cfg: TwinConfig, frame: SlopeFrame, height: GridField) -> list[Target]:
    rng = _rng(cfg, 13)
    half_u, half_v = cfg.slope_size_m[0] / 2.0, cfg.slope_size_m[1] / 2.0
    out: list[Target] = []
    tries = 0
    while len(out) < cfg.control_targets and tries < 1000:
        tries += 1
        u = float(rng.uniform(-half_u * 1.1, half_u * 1.1))
        v = float(rng.uniform(-half_v * 1.1, half_v * 1.1))
        if any(lobe_shape(lb, np.array([u]), np.array([v]))[0] > 0 for lb in _expanded(cfg.lobes, 20.0)):
            continue
        w = float(height.sample(np.array([u], np.float32), np.array([v], np.float32))[0])
        xyz = frame.to_world(np.array([u, v, w]))
        out.append(Target(f"gcp-{len(out) + 1}", u, v, 0.35, (float(xyz[0]), float(xyz[1]), float(xyz[2]))))
    return out


def _expanded(lobes: list[Lobe], margin_m: float) -> list[Lobe]:
    return [lb.model_copy(update={"half_length_u_m": lb.half_length_u_m + margin_m,
                                  "half_length_v_m": lb.half_length_v_m + margin_m}) for lb in lobes]


def _tiles(cfg: TwinConfig) -> tuple[F32, F32]:
    """Periodic luminance detail tiles: medium (0.08 m texels, 0.16-4 m) and fine (0.02 m, 0.04-0.3 m)."""
    rng = _rng(cfg, 14)
    medium = band_noise(rng, (2048, 2048), 0.08, 0.16, 4.0, 0.6)
    fine = band_noise(rng, (1024, 1024), 0.02, 0.04, 0.3, 0.3)
    return medium, fine


@functools.lru_cache(maxsize=6)
def build_scene(cfg_json: str) -> Scene:
    """Build the scene of a config given as JSON (cached: the same config is built once per process)."""
    cfg = TwinConfig.model_validate_json(cfg_json)
    frame = SlopeFrame.from_dip(cfg.inclination_deg, cfg.facing_azimuth_deg, np.array(cfg.origin_m, float))
    cameras = _cameras(cfg, frame)
    u0, u1, v0, v1 = _domain(cfg, frame, cameras)
    nx = round((u1 - u0) / HEIGHT_CELL_M) + 1
    ny = round((v1 - v0) / HEIGHT_CELL_M) + 1
    u_axis = np.asarray(u0 + HEIGHT_CELL_M * np.arange(nx), dtype=np.float64)[None, :]
    v_axis = np.asarray(v0 + HEIGHT_CELL_M * np.arange(ny), dtype=np.float64)[:, None]
    h, rock = _relief(cfg, u_axis, v_axis)
    albedo, grass = _materials(cfg, u_axis, v_axis, h, rock)
    height = GridField(u0, v0, HEIGHT_CELL_M, h)
    lobe_units: list[GridField] = []
    if cfg.lobes:
        lu0 = min(lb.centre_u_m - lb.half_length_u_m for lb in cfg.lobes) - 4.0
        lu1 = max(lb.centre_u_m + lb.half_length_u_m for lb in cfg.lobes) + 4.0
        lv0 = min(lb.centre_v_m - lb.half_length_v_m for lb in cfg.lobes) - 4.0
        lv1 = max(lb.centre_v_m + lb.half_length_v_m for lb in cfg.lobes) + 4.0
        lu0, lv0 = math.floor(lu0), math.floor(lv0)
        mx, my = math.ceil(lu1 - lu0) + 1, math.ceil(lv1 - lv0) + 1
        du, dv = np.meshgrid(lu0 + DISP_CELL_M * np.arange(mx), lv0 + DISP_CELL_M * np.arange(my))
        for lobe in cfg.lobes:
            unit = lobe_shape(lobe, du, dv)[..., None] * lobe_direction(lobe)[None, None, :]
            lobe_units.append(GridField(float(lu0), float(lv0), DISP_CELL_M, unit.astype(np.float32)))
    medium, fine = _tiles(cfg)
    scene = Scene(cfg, frame, cameras, height, GridField(u0, v0, HEIGHT_CELL_M, albedo),
                  GridField(u0, v0, HEIGHT_CELL_M, grass), lobe_units, medium, fine, [])
    scene.targets = _targets(cfg, frame, height)
    veg_rng = _rng(cfg, 15)
    scene.vegetation = np.stack([band_noise(veg_rng, (ny, nx), HEIGHT_CELL_M, 2.0, 40.0, 1.0) for _ in range(2)])
    return scene


def scene_for(cfg: TwinConfig) -> Scene:
    """The (cached) scene of a config."""
    return build_scene(cfg.model_dump_json())


# ---- epochs -------------------------------------------------------------------------------------------
def _jumps(cfg: TwinConfig, key_index: int, key: str, index: int) -> np.ndarray:
    total = np.zeros(3)
    for k in range(1, index + 1):
        if cfg.jump_probability > 0.0:
            rng = _rng(cfg, 21, key_index, k)
            if rng.uniform() < cfg.jump_probability:
                mag = rng.uniform(*cfg.jump_range_deg)
                d = rng.standard_normal(3)
                total += mag * d / np.linalg.norm(d)
        for (ep, cam, o, p, kk) in cfg.forced_jumps:
            if ep == k and cam == key:
                total += np.array([o, p, kk])
    return total


def start_time(cfg: TwinConfig) -> datetime:
    """Nominal UTC time of epoch 0 of a config."""
    return datetime.fromisoformat(cfg.start_utc.replace("Z", "+00:00")).astimezone(UTC)


def epoch_state(cfg: TwinConfig, index: int) -> EpochState:
    """The state of one epoch of a config (time, rotations, motion, light, weather); no rasters needed."""
    if index < 0:
        raise ValueError(f"epoch index {index} is negative")
    t = start_time(cfg) + timedelta(hours=cfg.interval_h * index)
    rng = _rng(cfg, 31, index)
    capture: dict[str, datetime] = {}
    rotation: dict[str, tuple[float, float, float]] = {}
    gain: dict[str, float] = {}
    common_gain = float(np.exp(rng.normal(0.0, cfg.exposure_sigma)))
    for ki, key in enumerate(CAMERA_KEYS):
        jitter = float(rng.uniform(-cfg.time_jitter_s, cfg.time_jitter_s))
        capture[key] = t + timedelta(milliseconds=round(jitter * 1000.0))
        noise = rng.standard_normal(3) * np.array(cfg.rotation_sigma_deg)
        rot = np.zeros(3) if index == 0 else noise + _jumps(cfg, ki, key, index)
        rotation[key] = (float(rot[0]), float(rot[1]), float(rot[2]))
        gain[key] = common_gain * float(np.exp(rng.normal(0.0, cfg.exposure_sigma / 2.0)))
    amps = tuple(lobe_amplitude(lb, index, cfg.epochs) for lb in cfg.lobes)
    weather = cfg.weather if index >= cfg.weather_from_epoch else "clear"
    light = cfg.light
    if light == "alternating":
        light = "morning" if index % 2 == 0 else "afternoon"
    base_az, base_el = {"noon": (200.0, 45.0), "morning": (110.0, 25.0), "afternoon": (250.0, 30.0)}[light]
    if cfg.sun_azimuth_deg is not None:
        base_az = cfg.sun_azimuth_deg
    if cfg.sun_elevation_deg is not None:
        base_el = cfg.sun_elevation_deg
    return EpochState(index, t, capture, rotation, amps, weather, base_az + float(rng.uniform(-6.0, 6.0)),
                      base_el + float(rng.uniform(-4.0, 4.0)), gain)
