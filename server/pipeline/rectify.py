"""Epipolar rectification of a pair from the two exterior orientations, with maps back to original pixels.

Construction (Fusiello, Trucco & Verri 2000; the same rotations as OpenCV's stereoRectify, which the tests
check): both rectified cameras keep their projection centres and share one attitude R_rect whose x axis is the
baseline C_right - C_left, whose z axis is the mean optical axis made orthogonal to x, y = z x x. Both share
the focal length (the mean of the originals, so the area of interest keeps full resolution) and the row
coordinate cy; each keeps its own cx so that its image centre stays in view (or, frame "fit", a larger
canvas holds each image's whole rectified footprint: strongly convergent pairs). Hence for a rectified left pixel
(x, y) with disparity d (right x = left x - d). A baseline along the image's columns (one camera above the
other) is rectified the same way: the rectified images are the pictures turned by about 90 deg, and the
"centre" canvas swaps the left image's width and height so that it still holds the picture:

    Z = f B / (d - doffs),   doffs = cx_left - cx_right,   X = (x - cx_left) Z / f,   Y = (y - cy) Z / f

in the rectified left camera frame (seed 002 sect. 4 step 4: epipolar resampling before matching).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.geometry.camera import Camera, CameraModel, Pose

Array = NDArray[np.float64]
F32 = NDArray[np.float32]


class RectifyError(ValueError):
    """The pair cannot be rectified (no baseline, cameras looking apart)."""


@dataclass(frozen=True)
class Rectification:
    """Rectified geometry of a pair: common attitude, intrinsics and the remap tables of both images."""

    width_px: int
    height_px: int
    focal_px: float
    cx_left_px: float
    cx_right_px: float
    cy_px: float
    baseline_m: float
    r_cw_rect: Array  # rectified camera -> world (both cameras)
    left: Camera  # original cameras
    right: Camera
    map_left: tuple[F32, F32]  # rectified pixel -> original left pixel (x map, y map)
    map_right: tuple[F32, F32]

    @property
    def doffs_px(self) -> float:
        """Disparity offset: d - doffs is the true parallax f B / Z."""
        return self.cx_left_px - self.cx_right_px

    def k_rect(self, side: str) -> Array:
        """Rectified camera matrix of 'left' or 'right'."""
        cx = self.cx_left_px if side == "left" else self.cx_right_px
        return np.array([[self.focal_px, 0.0, cx], [0.0, self.focal_px, self.cy_px], [0.0, 0.0, 1.0]])

    def rect_camera(self, side: str) -> Camera:
        """The rectified (distortion-free) camera of one side."""
        cx = self.cx_left_px if side == "left" else self.cx_right_px
        model = CameraModel(self.width_px, self.height_px, self.focal_px, self.focal_px, cx, self.cy_px)
        centre = (self.left if side == "left" else self.right).pose.centre_m
        return Camera(model, Pose(centre, self.r_cw_rect))

    def disparity_for_depth(self, depth_m: float) -> float:
        """Disparity of a point at depth_m along the rectified optical axis."""
        return self.focal_px * self.baseline_m / depth_m + self.doffs_px


def rectifying_rotation(left: Pose, right: Pose) -> Array:
    """R_cw of the common rectified attitude (columns: x along the baseline, y, z = mean viewing direction)."""
    base = np.asarray(right.centre_m, float) - np.asarray(left.centre_m, float)
    b = float(np.linalg.norm(base))
    if b < 1e-9:
        raise RectifyError("the two projection centres coincide: no baseline to rectify")
    x = base / b
    z_mean = left.r_cw[:, 2] + right.r_cw[:, 2]
    z = z_mean - x * float(z_mean @ x)
    if np.linalg.norm(z) < 1e-6 or float(left.r_cw[:, 2] @ right.r_cw[:, 2]) < 0.0:
        raise RectifyError("the cameras look in opposite directions or along the baseline: no stereo overlap")
    z /= np.linalg.norm(z)
    # the baseline in the left image: along its rows (the usual pair) or its columns (one camera above the
    # other, the rectified images then turned by 90 deg); within 45 deg of the image's -x the names are swapped
    along_x, along_y = float(x @ left.r_cw[:, 0]), float(x @ left.r_cw[:, 1])
    if along_x < -abs(along_y):
        raise RectifyError("the 'left' camera stands to the right of the 'right' camera (baseline points along "
                           "the image's -x): swap the cameras")
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def image_turned(camera: Camera, r_cw_rect: Array) -> bool:
    """Whether the camera's image x axis lies nearer the rectified columns than the rows (baseline vertical)."""
    x_rect = r_cw_rect.T @ camera.pose.r_cw[:, 0]
    return abs(float(x_rect[1])) > abs(float(x_rect[0]))


def _focal(left: Camera, right: Camera) -> float:
    """Focal length of both rectified cameras at scale 1, pixels."""
    return 0.5 * (left.model.fx_px + right.model.fx_px)


def row_difference_px(left: Camera, right: Camera, uv_left: Array, uv_right: Array) -> Array:
    """Rectified row of each left pixel minus that of its right partner (0 for a true pair), without maps.

    The same in every frame of rectify_pair at scale 1: the frames differ in canvas and principal points only.
    """
    r_cw = rectifying_rotation(left.pose, right.pose)
    pl = left.rays(np.asarray(uv_left, float)) @ r_cw
    pr = right.rays(np.asarray(uv_right, float)) @ r_cw
    return np.asarray(_focal(left, right) * (pl[:, 1] / pl[:, 2] - pr[:, 1] / pr[:, 2]), float)


def _map(camera: Camera, r_cw_rect: Array, k_rect: Array, size: tuple[int, int]) -> tuple[F32, F32]:
    r_rect_from_orig = r_cw_rect.T @ camera.pose.r_cw  # original camera frame -> rectified frame
    m = camera.model
    mx, my = cv2.initUndistortRectifyMap(m.k_matrix, m.dist_coeffs, r_rect_from_orig, k_rect, size,
                                         cv2.CV_32FC1)
    return np.asarray(mx, np.float32), np.asarray(my, np.float32)


def _footprint(cam: Camera, r_cw_rect: Array, f: float) -> Array:
    """Bounding box [x0, y0, x1, y1] of the image border in a rectified camera with principal point 0."""
    m = cam.model
    t = np.linspace(0.0, 1.0, 65)
    xs, ys = t * (m.width_px - 1), t * (m.height_px - 1)
    border = np.concatenate([np.column_stack([xs, np.zeros_like(xs)]),
                             np.column_stack([xs, np.full_like(xs, m.height_px - 1.0)]),
                             np.column_stack([np.zeros_like(ys), ys]),
                             np.column_stack([np.full_like(ys, m.width_px - 1.0), ys])])
    pc = cam.rays(border) @ r_cw_rect
    if not (pc[:, 2] > 1e-3).all():
        raise RectifyError("an image border looks away from the rectified axis: the 'fit' frame is unbounded")
    x, y = f * pc[:, 0] / pc[:, 2], f * pc[:, 1] / pc[:, 2]
    return np.array([x.min(), y.min(), x.max(), y.max()])


def _fit_frame(left: Camera, right: Camera, r_cw: Array, f: float, max_px: float) -> tuple[int, int, float, float,
                                                                                            float]:
    """Canvas and principal points holding each image's rectified footprint (the rows both images see).

    Above max_px pixels the canvas shrinks about the footprints' centres (the focal length is kept).
    """
    bl, br = _footprint(left, r_cw, f), _footprint(right, r_cw, f)
    y0, y1 = max(bl[1], br[1]), min(bl[3], br[3])
    if y1 <= y0:
        raise RectifyError("the two images share no rectified rows: no stereo overlap")
    spans = np.array([max(bl[2] - bl[0], br[2] - br[0]), y1 - y0]) + 1.0
    shrink = min(1.0, math.sqrt(max_px / float(spans[0] * spans[1])))
    w, h = (int(v) for v in np.floor(spans * shrink))
    cx_l = (w - 1) / 2.0 - 0.5 * float(bl[0] + bl[2])
    cx_r = (w - 1) / 2.0 - 0.5 * float(br[0] + br[2])
    cy = (h - 1) / 2.0 - 0.5 * (y0 + y1)
    return w, h, cx_l, cx_r, cy


def rectify_pair(left: Camera, right: Camera, scale: float = 1.0, frame: str = "centre",
                 max_pixels_factor: float = 4.0) -> Rectification:
    """Rectification of a pair (original, distorted images) from their calibrations and orientations.

    scale < 1 gives smaller rectified images (a coarse pass). frame "centre" (default): the left image's size
    (width and height swapped when the baseline runs along its columns), each original image centre in view;
    "fit": a canvas holding both images' whole rectified footprints (the rows both see), at most
    max_pixels_factor x the left image's pixels.
    """
    r_cw = rectifying_rotation(left.pose, right.pose)
    f = _focal(left, right) * scale
    if frame == "fit":
        max_px = max_pixels_factor * left.model.width_px * left.model.height_px * scale * scale
        w, h, cx_l, cx_r, cy = _fit_frame(left, right, r_cw, f, max_px)
    elif frame == "centre":
        w = round(left.model.width_px * scale)
        h = round(left.model.height_px * scale)
        if image_turned(left, r_cw):  # a baseline along the image's columns: the picture lies on its side
            w, h = h, w

        def centre_px(cam: Camera) -> Array:
            """Where the original image centre lands in a rectified camera with principal point at 0."""
            m = cam.model
            ray = cam.rays(np.array([[m.width_px / 2.0 - 0.5, m.height_px / 2.0 - 0.5]]))[0]
            pc = r_cw.T @ ray
            return np.array([f * pc[0] / pc[2], f * pc[1] / pc[2]])

        cl, cr = centre_px(left), centre_px(right)
        cx_l = w / 2.0 - 0.5 - float(cl[0])
        cx_r = w / 2.0 - 0.5 - float(cr[0])
        cy = h / 2.0 - 0.5 - 0.5 * float(cl[1] + cr[1])
    else:
        raise ValueError(f"rectified frame '{frame}': expected 'centre' or 'fit'")
    baseline = float(np.linalg.norm(right.pose.centre_m - left.pose.centre_m))
    k_l = np.array([[f, 0.0, cx_l], [0.0, f, cy], [0.0, 0.0, 1.0]])
    k_r = np.array([[f, 0.0, cx_r], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return Rectification(
        width_px=w, height_px=h, focal_px=f, cx_left_px=cx_l, cx_right_px=cx_r, cy_px=cy,
        baseline_m=baseline, r_cw_rect=r_cw, left=left, right=right,
        map_left=_map(left, r_cw, k_l, (w, h)), map_right=_map(right, r_cw, k_r, (w, h)),
    )


def remap_image(image: NDArray[np.uint8], maps: tuple[F32, F32]) -> NDArray[np.uint8]:
    """Resample an original image into the rectified geometry (bicubic, black outside)."""
    out = cv2.remap(image, maps[0], maps[1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.asarray(out, np.uint8)


def valid_mask(rect: Rectification, side: str) -> NDArray[np.bool_]:
    """Rectified pixels whose source lies inside the original image."""
    cam = rect.left if side == "left" else rect.right
    mx, my = rect.map_left if side == "left" else rect.map_right
    inside: NDArray[np.bool_] = ((mx >= 0) & (mx <= cam.model.width_px - 1)
                                 & (my >= 0) & (my <= cam.model.height_px - 1))
    return inside


def rectified_to_original(rect: Rectification, side: str, uv_rect: Array) -> Array:
    """Rectified pixel coordinates (N, 2) of one side to original (distorted) pixel coordinates (N, 2)."""
    cam = rect.left if side == "left" else rect.right
    k = rect.k_rect(side)
    uv = np.asarray(uv_rect, float)
    dirs = np.stack([(uv[:, 0] - k[0, 2]) / k[0, 0], (uv[:, 1] - k[1, 2]) / k[1, 1], np.ones(len(uv))], axis=1)
    world_dirs = dirs @ rect.r_cw_rect.T
    pts = cam.pose.centre_m + world_dirs * 1000.0
    return cam.project(pts)


def original_to_rectified(rect: Rectification, side: str, uv: Array) -> Array:
    """Original (distorted) pixel coordinates (N, 2) of one side to rectified pixel coordinates (N, 2)."""
    cam = rect.left if side == "left" else rect.right
    rays = cam.rays(np.asarray(uv, float))
    pc = rays @ rect.r_cw_rect
    k = rect.k_rect(side)
    return np.stack([k[0, 0] * pc[:, 0] / pc[:, 2] + k[0, 2], k[1, 1] * pc[:, 1] / pc[:, 2] + k[1, 2]], axis=1)
