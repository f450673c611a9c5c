"""The reference picture's stabilisation features kept in a file: read back while picture, mask and settings
are the same, recomputed when any of them changes or the file is damaged, and the stabilisation identical."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import server.pipeline.stabilise_features as features_mod
from server.pipeline.reference_features import ReferenceFeatures
from server.pipeline.stabilise import StabiliseParams, focal_camera, stabilise
from shared.fsutil import sha256_file

H, W = 480, 720
CAM = focal_camera(W, H, 1600.0)


def texture(seed: int) -> np.ndarray:
    """Multi-scale random texture (rock and scree at several scales)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W), np.float32)
    for s in (2, 4, 8, 16, 32):
        n = rng.standard_normal((H // s + 2, W // s + 2)).astype(np.float32)
        img += cv2.resize(n, (W, H), interpolation=cv2.INTER_CUBIC) * s**0.5
    out: np.ndarray = np.clip(128 + 45 * (img - img.mean()) / img.std(), 0, 255).astype(np.uint8)
    return out


def turned(image: np.ndarray, phi_deg: float) -> np.ndarray:
    """The picture after the box turned by phi about the camera's y axis (H = K R K^-1)."""
    k = CAM.k_matrix
    r = cv2.Rodrigues(np.array([0.0, math.radians(phi_deg), 0.0]))[0]
    out: np.ndarray = cv2.warpPerspective(image, k @ r @ np.linalg.inv(k), (W, H), flags=cv2.INTER_CUBIC,
                                          borderMode=cv2.BORDER_REFLECT)
    return out


def mask(hole: bool = False) -> np.ndarray:
    """The stable area; with a hole in the middle (its bounding box stays the same)."""
    m = np.zeros((H, W), np.uint8)
    m[40:440, 60:660] = 255
    if hole:
        m[160:320, 240:480] = 0
    return m


PARAMS = StabiliseParams(max_detect_px=500, extra_corners=300)
NAMES = {"sift-0.694444", "corners", "grown_mask"}  # what stabilise keeps of the reference and its mask


@pytest.fixture()
def counted_sift(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Every SIFT detection's image size (the reference's and the image's)."""
    calls: list[int] = []
    real = features_mod._sift

    def sift(image: np.ndarray, *args: object) -> object:
        calls.append(image.size)
        return real(image, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(features_mod, "_sift", sift)
    return calls


def test_second_epoch_reads_the_reference_features_and_gets_the_same_result(tmp_path: Path,
                                                                             counted_sift: list[int]) -> None:
    ref, img = texture(1), turned(texture(1), 0.3)
    plain = stabilise(ref, img, CAM, mask(), params=PARAMS, rng=3)
    assert plain.verdict == "ok" and abs(abs(plain.rotation_deg[1]) - 0.3) < 0.02
    detections_without_cache = len(counted_sift)
    path = tmp_path / "ref" / "left.npz"
    with ReferenceFeatures(path, "sha-of-ref") as first:
        built = stabilise(ref, img, CAM, mask(), params=PARAMS, rng=3, reference_features=first)
        assert not path.exists()  # written once, when the epoch is done with it
    assert path.is_file() and first.hits == [] and set(first.misses) == NAMES
    second = ReferenceFeatures(path, "sha-of-ref")
    counted_sift.clear()
    read = stabilise(ref, img, CAM, mask(), params=PARAMS, rng=3, reference_features=second)
    assert second.misses == [] and set(second.hits) == NAMES
    assert len(counted_sift) == detections_without_cache // 2  # the image's SIFT only
    assert plain.to_dict() == built.to_dict() == read.to_dict()


def test_a_changed_mask_or_setting_is_recomputed(tmp_path: Path) -> None:
    ref, img = texture(2), turned(texture(2), -0.2)
    path = tmp_path / "right.npz"
    with ReferenceFeatures(path, "a") as cache:
        stabilise(ref, img, CAM, mask(), params=PARAMS, rng=0, reference_features=cache)
    other_mask = ReferenceFeatures(path, "a")
    got = stabilise(ref, img, CAM, mask(hole=True), params=PARAMS, rng=0, reference_features=other_mask)
    assert set(other_mask.misses) == NAMES
    assert got.to_dict() == stabilise(ref, img, CAM, mask(hole=True), params=PARAMS, rng=0).to_dict()
    fewer = StabiliseParams(max_detect_px=500, extra_corners=200, max_features=1500, max_rotation_deg=2.0)
    other_params = ReferenceFeatures(path, "a")
    stabilise(ref, img, CAM, mask(), params=fewer, rng=0, reference_features=other_params)
    assert set(other_params.misses) == NAMES


def test_a_new_reference_picture_ignores_the_old_features(tmp_path: Path) -> None:
    """Keyed by the picture file's SHA-256: the old reference's features would give the old reference's answer."""
    old_ref, new_ref = texture(3), turned(texture(3), 0.5)
    img = turned(new_ref, 0.25)
    files = []
    for name, picture in (("old.png", old_ref), ("new.png", new_ref)):
        assert cv2.imwrite(str(tmp_path / name), picture)
        files.append(tmp_path / name)
    path = tmp_path / "cache" / "left.npz"
    with ReferenceFeatures(path, sha256_file(files[0])) as old:
        stabilise(old_ref, img, CAM, mask(), params=PARAMS, rng=0, reference_features=old)
    cache = ReferenceFeatures(path, sha256_file(files[1]))
    got = stabilise(new_ref, img, CAM, mask(), params=PARAMS, rng=0, reference_features=cache)
    assert cache.hits == []
    assert got.to_dict() == stabilise(new_ref, img, CAM, mask(), params=PARAMS, rng=0).to_dict()
    assert abs(abs(got.rotation_deg[1]) - 0.25) < 0.02


def test_a_damaged_file_is_rebuilt_and_an_unwritable_folder_only_costs_time(tmp_path: Path) -> None:
    path = tmp_path / "left.npz"
    path.write_bytes(b"PK\x03\x04 not a zip")
    calls: list[int] = []

    def compute() -> dict[str, np.ndarray]:
        calls.append(1)
        return {"points": np.arange(6.0).reshape(3, 2)}

    with ReferenceFeatures(path, "a") as cache:
        got = cache.get("corners", {"count": 3}, compute)
    again = ReferenceFeatures(path, "a").get("corners", {"count": 3}, compute)
    assert calls == [1] and np.array_equal(got["points"], again["points"])
    blocked = tmp_path / "file-not-folder"
    blocked.write_text("x")
    with ReferenceFeatures(blocked / "left.npz", "a") as cache:
        assert np.array_equal(cache.get("corners", {"count": 3}, compute)["points"], got["points"])
    assert calls == [1, 1] and blocked.read_text() == "x"


def test_binary_masks_by_threshold_are_the_where_definition() -> None:
    rng = np.random.default_rng(9)
    m = (rng.integers(0, 4, (97, 131)) * 60).astype(np.uint8)
    for a in (m, m[3:90, 5:120], m.T, (m > 100), m.astype(np.int32) - 60):
        want = np.where(a > 0, 255, 0).astype(np.uint8)
        got = features_mod._binary(a)  # type: ignore[arg-type]
        assert got.dtype == np.uint8 and np.array_equal(got, want)
