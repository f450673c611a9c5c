"""Pinhole camera with Brown distortion (OpenCV's k1 k2 p1 p2 k3 convention) and exterior orientation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.config.site import CameraSection, Orientation
from shared.geometry.rotation import opk_deg_to_r_cw, r_cw_to_opk_deg

Array = NDArray[np.float64]


@dataclass(frozen=True)
class CameraModel:
    """Interior orientation: image size, K and distortion coefficients (k1, k2, p1, p2, k3)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @property
    def k_matrix(self) -> Array:
        """The 3x3 camera matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> Array:
        """Distortion coefficients in OpenCV order (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    def scaled(self, factor: float) -> CameraModel:
        """The same camera with the image resampled by factor (pixel centres at integer coordinates)."""
        width = round(self.width_px * factor)
        height = round(self.height_px * factor)
        return CameraModel(
            width, height, self.fx_px * factor, self.fy_px * factor,
            (self.cx_px + 0.5) * factor - 0.5, (self.cy_px + 0.5) * factor - 0.5,
            self.k1, self.k2, self.p1, self.p2, self.k3,
        )

    def distort_normalised(self, xy: Array) -> Array:
        """Apply the Brown model to normalised image coordinates (N, 2)."""
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalised(self, xy_d: Array, iterations: int = 20) -> Array:
        """Invert the Brown model by fixed-point iteration (converges for the small distortions of long lenses)."""
        xy = xy_d.copy()
        for _ in range(iterations):
            x, y = xy[..., 0], xy[..., 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
            dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
            dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
            xy = np.stack([(xy_d[..., 0] - dx) / radial, (xy_d[..., 1] - dy) / radial], axis=-1)
        return xy

    def normalised_to_pixels(self, xy: Array, distort: bool = True) -> Array:
        """Normalised coordinates to pixel coordinates, with distortion unless asked not to."""
        d = self.distort_normalised(xy) if distort else xy
        return np.stack([d[..., 0] * self.fx_px + self.cx_px, d[..., 1] * self.fy_px + self.cy_px], axis=-1)

    def pixels_to_normalised(self, uv: Array, undistort: bool = True) -> Array:
        """Pixel coordinates to normalised (undistorted unless asked not to) coordinates."""
        xy = np.stack([(uv[..., 0] - self.cx_px) / self.fx_px, (uv[..., 1] - self.cy_px) / self.fy_px], axis=-1)
        return self.undistort_normalised(xy) if undistort else xy


@dataclass(frozen=True)
class Pose:
    """Exterior orientation: projection centre (world, metres) and R_cw (OpenCV camera -> world)."""

    centre_m: Array
    r_cw: Array = field(repr=False)

    @property
    def r_wc(self) -> Array:
        """World -> camera rotation."""
        return self.r_cw.T

    @property
    def opk_deg(self) -> tuple[float, float, float]:
        """omega-phi-kappa in degrees."""
        return r_cw_to_opk_deg(self.r_cw)

    def world_to_camera(self, xyz: Array) -> Array:
        """World points (N, 3) into the OpenCV camera frame."""
        out: Array = (np.asarray(xyz, float) - self.centre_m) @ self.r_cw
        return out


@dataclass(frozen=True)
class Camera:
    """A calibrated, oriented camera."""

    model: CameraModel
    pose: Pose

    def project(self, xyz: Array, distort: bool = True) -> Array:
        """World points (N, 3) to pixel coordinates (N, 2); points behind the camera give NaN."""
        pc = self.pose.world_to_camera(xyz)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        return self.model.normalised_to_pixels(xy, distort=distort)

    def rays(self, uv: Array) -> Array:
        """Unit ray directions in world coordinates for pixels (N, 2) of the distorted image."""
        xy = self.model.pixels_to_normalised(uv)
        d = np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d @ self.pose.r_wc


def camera_from_site(section: CameraSection) -> Camera:
    """Build a Camera from a site.toml camera section (which must have an orientation)."""
    if section.orientation is None:
        raise ValueError(f"camera of station '{section.station_id}' has no [orientation] in site.toml")
    o = section.orientation
    model = CameraModel(section.width_px, section.height_px, section.fx_px, section.fy_px,
                        section.cx_px, section.cy_px, section.k1, section.k2, section.p1, section.p2, section.k3)
    pose = Pose(np.array([o.x_m, o.y_m, o.z_m]), opk_deg_to_r_cw(o.omega_deg, o.phi_deg, o.kappa_deg))
    return Camera(model, pose)


def orientation_from_pose(pose: Pose) -> Orientation:
    """The site.toml orientation section for a pose."""
    omega, phi, kappa = pose.opk_deg
    x, y, z = (float(v) for v in pose.centre_m)
    return Orientation(x_m=x, y_m=y, z_m=z, omega_deg=omega, phi_deg=phi, kappa_deg=kappa)
