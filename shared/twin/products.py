"""What the twin hands out: site.toml contents, capture sidecars and per-epoch truth (arrays + JSON)."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared import __version__
from shared.config.site import ControlPoint, ImagePolygon, SiteConfig, VirtualPoint
from shared.geometry.camera import Camera, orientation_from_pose
from shared.geometry.rotation import small_rotation_cam
from shared.twin.fields import F32
from shared.twin.imaging import RenderOptions, encode_jpeg, render_image
from shared.twin.raytrace import Surface, coarse_depth
from shared.twin.scene import CAMERA_KEYS, Scene, lobe_direction, lobe_shape
from shared.wire import (
    CaptureSidecar,
    ClockState,
    Exposure,
    ImageFile,
    SensorReadings,
    format_utc,
    make_capture_id,
)

TRUTH_FORMAT_VERSION = 1
CAMERA_ID = "cam"


@dataclass(frozen=True)
class Capture:
    """One rendered picture as a camera station would deliver it: JPEG bytes and the capture sidecar."""

    camera_key: str
    epoch: int
    file_name: str
    jpeg: bytes
    sidecar: CaptureSidecar
    rgb: NDArray[np.uint8]
    truth: dict[str, Any]


def _camera_section(scene: Scene, key: str) -> dict[str, Any]:
    cam = scene.cameras[key]
    m = cam.model
    return {
        "station_id": key, "camera_id": CAMERA_ID, "width_px": m.width_px, "height_px": m.height_px,
        "pixel_size_um": scene.config.camera.pixel_size_um / scene.config.scale,
        "fx_px": m.fx_px, "fy_px": m.fy_px, "cx_px": m.cx_px, "cy_px": m.cy_px,
        "k1": m.k1, "k2": m.k2, "k3": m.k3, "p1": m.p1, "p2": m.p2,
        "orientation": orientation_from_pose(cam.pose).model_dump(),
    }


def _reference_points(scene: Scene, u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    w = scene.height.sample(u.astype(np.float32), v.astype(np.float32)).astype(np.float64)
    return scene.frame.to_world(np.stack([u, v, w], axis=-1))


def _clamped_polygon(cam: Camera, xyz: NDArray[np.float64]) -> list[tuple[float, float]]:
    uv = cam.project(xyz)
    m = cam.model
    uv[:, 0] = np.clip(uv[:, 0], 0.0, m.width_px - 1.0)
    uv[:, 1] = np.clip(uv[:, 1], 0.0, m.height_px - 1.0)
    return [(round(float(a), 2), round(float(b), 2)) for a, b in uv]


def _ellipse(scene: Scene, grow_m: float) -> list[NDArray[np.float64]]:
    out = []
    for lobe in scene.config.lobes:
        a = np.linspace(0.0, 2 * np.pi, 48, endpoint=False)
        u = lobe.centre_u_m + (lobe.half_length_u_m + grow_m) * np.sin(a)
        v = lobe.centre_v_m + (lobe.half_length_v_m + grow_m) * np.cos(a)
        out.append(_reference_points(scene, u, v))
    return out


def site_config(scene: Scene) -> SiteConfig:
    """The site.toml of a twin: calibration at the render scale, true reference orientations, areas, points."""
    cfg = scene.config
    stable: list[ImagePolygon] = []
    aoi: list[ImagePolygon] = []
    su, sv = cfg.slope_size_m[0] / 2.0, cfg.slope_size_m[1] / 2.0
    t = np.linspace(0.0, 1.0, 12, endpoint=False)
    rect_u = np.concatenate([-su + 2 * su * t, np.full(12, su), su - 2 * su * t, np.full(12, -su)])
    rect_v = np.concatenate([np.full(12, -sv), -sv + 2 * sv * t, np.full(12, sv), sv - 2 * sv * t])
    slope_xyz = _reference_points(scene, rect_u, rect_v)
    for key in CAMERA_KEYS:
        cam = scene.cameras[key]
        w, h = cam.model.width_px, cam.model.height_px
        aoi.append(ImagePolygon(name="slope", camera=key, vertices_px=_clamped_polygon(cam, slope_xyz)))
        boxes = []
        for i, ring in enumerate(_ellipse(scene, 0.0)):
            aoi.append(ImagePolygon(name=f"lobe-{i + 1}", camera=key, vertices_px=_clamped_polygon(cam, ring)))
        for ring in _ellipse(scene, 12.0):
            uv = cam.project(ring)
            boxes.append((uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()))
        if boxes:
            x0 = max(0.0, min(b[0] for b in boxes))
            y0 = max(0.0, min(b[1] for b in boxes))
            x1 = min(w - 1.0, max(b[2] for b in boxes))
            y1 = min(h - 1.0, max(b[3] for b in boxes))
        else:
            x0 = y0 = x1 = y1 = -1.0
        strips = {
            "stable-left": (0.0, 0.0, x0 - 1.0, h - 1.0), "stable-right": (x1 + 1.0, 0.0, w - 1.0, h - 1.0),
            "stable-top": (x0, 0.0, x1, y0 - 1.0), "stable-bottom": (x0, y1 + 1.0, x1, h - 1.0),
        }
        if not boxes:
            strips = {"stable-all": (0.0, 0.0, w - 1.0, h - 1.0)}
        for name, (a, b, c, d) in strips.items():
            if c - a >= 0.03 * w and d - b >= 0.03 * h:
                verts = [(round(a, 2), round(b, 2)), (round(c, 2), round(b, 2)),
                         (round(c, 2), round(d, 2)), (round(a, 2), round(d, 2))]
                stable.append(ImagePolygon(name=name, camera=key, vertices_px=verts))
    vps: list[VirtualPoint] = []
    for i, lobe in enumerate(cfg.lobes):
        pts = [(0.0, 0.0, "centre"), (0.0, -0.5, "upper part"), (0.0, 0.5, "lower part"), (0.4, 0.0, "flank")]
        for j, (fu, fv, what) in enumerate(pts):
            u = lobe.centre_u_m + fu * lobe.half_length_u_m
            v = lobe.centre_v_m + fv * lobe.half_length_v_m
            xyz = _reference_points(scene, np.array([u]), np.array([v]))[0]
            vps.append(VirtualPoint(id=f"lobe{i + 1}-{j + 1}", zone=f"lobe-{i + 1}", x_m=float(xyz[0]),
                                    y_m=float(xyz[1]), z_m=float(xyz[2]), description=f"lobe {i + 1} {what}"))
    for j, tg in enumerate(scene.targets[:3]):
        x, y, z = tg.world_m
        vps.append(VirtualPoint(id=f"stable-{j + 1}", zone="stable", x_m=x, y_m=y, z_m=z,
                                description=f"stable ground at control target {tg.id}"))
    near, far = _depth_range(scene)
    return SiteConfig(
        site_id=cfg.site_id, crs_epsg=cfg.crs_epsg, depth_range_m=(near, far),
        cameras={key: _camera_section(scene, key) for key in CAMERA_KEYS},  # type: ignore[misc]
        stable_areas=stable, areas_of_interest=aoi, virtual_points=vps,
        control_points=[ControlPoint(id=tg.id, x_m=tg.world_m[0], y_m=tg.world_m[1], z_m=tg.world_m[2],
                                     description=f"painted target: black disc r = {tg.radius_m} m on white")
                        for tg in scene.targets],
    )


def _depth_range(scene: Scene) -> tuple[float, float]:
    """Nearest and farthest surface range over both reference images (coarse lattice), with 10 % margin."""
    lo, hi = math.inf, 0.0
    surface = Surface.of(scene.height, None)
    for key in CAMERA_KEYS:
        cam = scene.cameras[key]
        stride = max(4, cam.model.width_px // 64)
        depth, _, _ = coarse_depth(cam, scene.frame.axes, scene.frame.to_slope(cam.pose.centre_m), surface, stride)
        lo, hi = min(lo, float(depth.min())), max(hi, float(depth.max()))
    return round(lo * 0.9, 1), round(hi * 1.1, 1)


def rotation_truth(scene: Scene, key: str, index: int) -> dict[str, Any]:
    """The box rotation of an epoch: angles, the applied R_cw, and the homographies it implies."""
    o, p, k = scene.epoch(index).rotation_deg[key]
    d = small_rotation_cam(math.radians(o), math.radians(p), math.radians(k))
    kmat = scene.cameras[key].model.k_matrix
    kinv = np.linalg.inv(kmat)
    cam = scene.camera_at(key, index)
    return {
        "omega_deg": o, "phi_deg": p, "kappa_deg": k, "frame": "opencv-camera",
        "delta_r": d.tolist(),
        "r_cw": cam.pose.r_cw.tolist(),
        "homography_reference_to_epoch": (kmat @ d.T @ kinv).tolist(),
        "homography_epoch_to_reference": (kmat @ d @ kinv).tolist(),
    }


def make_capture(scene: Scene, key: str, index: int, when: datetime | None = None,
                 options: RenderOptions | None = None) -> Capture:
    """Render one picture and build its sidecar (time: the epoch's capture time unless `when` is given)."""
    cfg = scene.config
    state = scene.epoch(index)
    img = render_image(scene, key, index, options)
    jpeg = encode_jpeg(img.rgb, cfg.jpeg_quality)
    captured = when if when is not None else state.capture_utc[key]
    file_name = f"{key}.jpg"
    offset = (state.capture_utc[key] - state.time_utc).total_seconds()
    sidecar = CaptureSidecar(
        station_id=key, camera_id=CAMERA_ID,
        capture_id=make_capture_id(key, CAMERA_ID, captured, index % 10000),
        captured_at_utc=captured,
        monotonic_s=1000.0 + (captured - scene.start_utc()).total_seconds() % 1e9,
        clock=ClockState(offset_s=round(offset, 3), synced=True, source="twin"),
        exposure=Exposure(iso=100, aperture_f=8.0, shutter_s=round(1.0 / (250.0 * state.gain[key]), 6),
                          focal_length_mm=cfg.camera.focal_mm),
        image=ImageFile(file_name=file_name, byte_size=len(jpeg), sha256=hashlib.sha256(jpeg).hexdigest(),
                        width_px=img.rgb.shape[1], height_px=img.rgb.shape[0]),
        sensors=SensorReadings(battery_v=round(12.8 - 0.002 * (index % 200), 3),
                               box_temperature_c=round(8.0 + 6.0 * math.sin(index / 5.0), 2),
                               camera_temperature_c=round(10.0 + 6.0 * math.sin(index / 5.0), 2),
                               humidity_pct=40.0),
        software_version=f"slopewatch-twin {__version__}",
    )
    truth = {"epoch": index, "rotation": rotation_truth(scene, key, index), "weather": state.weather,
             "gain": state.gain[key], "converged_fraction": img.converged_fraction}
    return Capture(key, index, file_name, jpeg, sidecar, img.rgb, truth)


FINE_MARGIN_M = 30.0
FINE_CELL_M = 0.25


def fine_dem(scene: Scene, index: int) -> tuple[NDArray[np.float64], NDArray[np.float64], F32]:
    """The epoch's slope-frame DEM at 0.25 m over the slope rectangle + 30 m (Eulerian heights along Ze).

    Its nodes include those of the 0.5 m reference height grid, so bilinear interpolation reproduces
    stable ground exactly; on moved ground it is within ~1 cm RMS of the exact surface (the 2 m grid,
    which misses boulders, is ~0.24 m RMS off). For exact values anywhere use true_surface_w().
    """
    g = scene.height
    gu, gv = g.axes()
    half_u = scene.config.slope_size_m[0] / 2.0 + FINE_MARGIN_M
    half_v = scene.config.slope_size_m[1] / 2.0 + FINE_MARGIN_M
    j0, j1 = np.searchsorted(gu, -half_u), np.searchsorted(gu, half_u, side="right")
    i0, i1 = np.searchsorted(gv, -half_v), np.searchsorted(gv, half_v, side="right")
    u = gu[j0] + FINE_CELL_M * np.arange(round((gu[j1 - 1] - gu[j0]) / FINE_CELL_M) + 1)
    v = gv[i0] + FINE_CELL_M * np.arange(round((gv[i1 - 1] - gv[i0]) / FINE_CELL_M) + 1)
    uu, vv = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
    h, _, _, _, _ = scene.surface(index).evaluate(uu.ravel(), vv.ravel())
    return u, v, h.reshape(uu.shape).astype(np.float32)


def truth_arrays(scene: Scene, index: int) -> dict[str, NDArray[Any]]:
    """The truth grids of one epoch (see shared/twin/README.md for every array)."""
    cfg = scene.config
    g = scene.height
    (gu, gv) = g.axes()
    cell = cfg.truth_cell_m
    u = np.arange(gu[0], gu[-1] + 1e-9, cell)
    v = np.arange(gv[0], gv[-1] + 1e-9, cell)
    uu, vv = np.meshgrid(u, v)
    uf, vf = uu.astype(np.float32).ravel(), vv.astype(np.float32).ravel()
    w0 = g.sample(uf, vf)
    disp = scene.displacement(index)
    d = np.zeros((uf.size, 3), np.float32) if disp is None else disp.sample(uf, vf)
    lagr = np.stack([uf + d[:, 0], vf + d[:, 1], w0 + d[:, 2]], axis=-1)
    surface = scene.surface(index)
    dem, _, _, _, _ = surface.evaluate(uf, vf)
    weight = np.zeros(uf.size)
    for lobe in cfg.lobes:
        weight = np.maximum(weight, lobe_shape(lobe, uu.ravel(), vv.ravel()))
    shape = uu.shape
    frame = scene.frame
    fu, fv, fine = fine_dem(scene, index)
    return {
        "format_version": np.array(TRUTH_FORMAT_VERSION),
        "fine_u_m": fu, "fine_v_m": fv, "fine_dem_w_m": fine,
        "u_m": u, "v_m": v,
        "reference_w_m": w0.reshape(shape),
        "displacement_slope_m": d.reshape(*shape, 3),
        "displacement_world_m": frame.vectors_to_world(d.astype(np.float64)).reshape(*shape, 3).astype(np.float32),
        "surface_slope_m": lagr.reshape(*shape, 3),
        "surface_world_m": frame.to_world(lagr.astype(np.float64)).reshape(*shape, 3),
        "dem_w_m": dem.reshape(shape),
        "dem_world_m": frame.to_world(np.stack([uu.ravel(), vv.ravel(), dem.astype(np.float64)], -1)).reshape(
            *shape, 3),
        "moving_weight": weight.reshape(shape).astype(np.float32),
    }


def truth_document(scene: Scene, index: int, captures: dict[str, Capture] | None = None) -> dict[str, Any]:
    """The JSON half of an epoch's truth."""
    cfg = scene.config
    state = scene.epoch(index)
    disp = scene.displacement(index)
    frame = scene.frame
    lobes = []
    for lobe, amp in zip(cfg.lobes, state.lobe_amplitude_m, strict=True):
        dvec = lobe_direction(lobe)
        lobes.append({"amplitude_m": amp, "direction_slope": dvec.tolist(),
                      "direction_world": frame.vectors_to_world(dvec).tolist(),
                      "centre_slope_m": [lobe.centre_u_m, lobe.centre_v_m], "history": lobe.history})
    doc: dict[str, Any] = {
        "format_version": TRUTH_FORMAT_VERSION,
        "epoch": index,
        "time_utc": format_utc(state.time_utc),
        "capture_utc": {k: format_utc(t) for k, t in state.capture_utc.items()},
        "weather": state.weather,
        "sun": {"azimuth_deg": state.sun_azimuth_deg, "elevation_deg": state.sun_elevation_deg},
        "exposure_gain": state.gain,
        "rotations": {k: rotation_truth(scene, k, index) for k in CAMERA_KEYS},
        "lobes": lobes,
        "max_displacement_m": 0.0 if disp is None else float(np.linalg.norm(disp.values, axis=-1).max()),
        "slope_frame": {"origin_world_m": frame.origin_m.tolist(), "axes_rows_world": frame.axes.tolist(),
                        "inclination_deg": cfg.inclination_deg},
        "grid": {"cell_m": cfg.truth_cell_m, "definition": "material points at reference (u, v); see README"},
        "displacement_definition": {
            "cell_m": None if disp is None else disp.cell_m,
            "u0_m": None if disp is None else disp.u0_m, "v0_m": None if disp is None else disp.v0_m,
        },
    }
    if captures:
        doc["captures"] = {k: {"file": f"epochs/{index:03d}/{c.file_name}", "capture_id": c.sidecar.capture_id,
                               "converged_fraction": c.truth["converged_fraction"]}
                           for k, c in captures.items()}
    return doc


def true_surface_w(scene: Scene, epoch: int, u_m: NDArray[Any], v_m: NDArray[Any]) -> NDArray[np.float64]:
    """Exact height along Ze of the epoch's surface above slope-plane points (u, v) (Eulerian DEM)."""
    u = np.asarray(u_m, np.float32).ravel()
    v = np.asarray(v_m, np.float32).ravel()
    h, _, _, _, _ = scene.surface(epoch).evaluate(u, v)
    return h.astype(np.float64).reshape(np.shape(u_m))


def true_displacement(scene: Scene, xyz_world: NDArray[Any], epoch_from: int, epoch_to: int) -> NDArray[np.float64]:
    """Exact 3D world displacement, from epoch_from to epoch_to, of the ground at world points of epoch_from.

    The points should lie on the epoch_from surface (e.g. triangulated there); their slope-plane position
    identifies the material point m (p = m + D_from(m)), whose motion is D_to(m) - D_from(m).
    """
    pts = np.asarray(xyz_world, np.float64).reshape(-1, 3)
    s = scene.frame.to_slope(pts).astype(np.float32)
    mu, mv, _ = scene.surface(epoch_from).material(s[:, 0], s[:, 1])

    def d(epoch: int) -> NDArray[np.float64]:
        disp = scene.displacement(epoch)
        if disp is None:
            return np.zeros((len(pts), 3))
        return disp.sample(mu, mv).astype(np.float64)

    vec = scene.frame.vectors_to_world(d(epoch_to) - d(epoch_from))
    return vec.reshape(np.shape(xyz_world))
