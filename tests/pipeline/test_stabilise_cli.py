"""`slopewatch pipeline stabilise`: JSON output, site.toml cameras, bad input refused with nothing written."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.cli import main
from shared.geometry.rotation import small_rotation_cam

DATA = Path(__file__).resolve().parents[1] / "data"
FX, FY, CX, CY = 651.4462353114224, 653.7348054191838, 376.27522319223914, 280.1106539526218
ANGLES = (0.1, 0.05, -0.08)

SITE = """
format_version = 1
site_id = "leuven"
crs_epsg = 2056

[cameras.left]
station_id = "box1"
width_px = {w}
height_px = 563
fx_px = {fx}
fy_px = {fy}
cx_px = {cx}
cy_px = {cy}

[cameras.left.orientation]
x_m = 0.0
y_m = 0.0
z_m = 0.0
omega_deg = 90.0
phi_deg = 0.0
kappa_deg = 0.0

[[stable_areas]]
name = "all"
camera = "left"
vertices_px = [[0.0, 0.0], [750.0, 0.0], [750.0, 562.0], [0.0, 562.0]]
"""


@pytest.fixture()
def pair(tmp_path: Path) -> tuple[Path, Path]:
    a = cv2.imread(str(DATA / "leuven/leuvenA.jpg"))
    assert a is not None
    k = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])
    r = small_rotation_cam(*(math.radians(x) for x in ANGLES))
    moved = cv2.warpPerspective(a, k @ r @ np.linalg.inv(k), (751, 563),
                                flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    ref, img = tmp_path / "ref.png", tmp_path / "img.png"
    cv2.imwrite(str(ref), a)
    cv2.imwrite(str(img), moved)
    return ref, img


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["pipeline", "stabilise", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_json_output_with_focal(pair: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    ref, img = pair
    code, out, _ = _run(["--reference", str(ref), "--image", str(img), "--focal-px", str(FX), "--json"], capsys)
    assert code == 0
    d = json.loads(out)
    assert d["verdict"] == "ok" and d["reason"] == "" and d["model"] == "rotation"
    assert set(d["rotation_deg"]) == {"omega", "phi", "kappa"}
    assert len(d["homography"]) == 3 and all(len(row) == 3 for row in d["homography"])
    assert d["inliers"] > 50 and 0 < d["coverage"] <= 1 and d["residual_px"] < 0.5
    # the focal is right but the principal point is assumed central: angles close, not exact
    assert abs(d["rotation_deg"]["kappa"] - ANGLES[2]) < 0.01


def test_site_camera_gives_exact_angles_and_writes_corrected_image(
        pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ref, img = pair
    site = tmp_path / "site.toml"
    site.write_text(SITE.format(w=751, fx=FX, fy=FY, cx=CX, cy=CY))
    out_img = tmp_path / "corrected.png"
    code, out, _ = _run(["--reference", str(ref), "--image", str(img), "--site", str(site), "--camera", "left",
                         "--output", str(out_img), "--json"], capsys)
    assert code == 0
    d = json.loads(out)
    got = [d["rotation_deg"][k] for k in ("omega", "phi", "kappa")]
    assert np.abs(np.array(got) - ANGLES).max() < 0.002
    assert d["camera_attitude_deg"]["omega"] == pytest.approx(90.0 + ANGLES[0], abs=0.01)
    corrected = cv2.imread(str(out_img), cv2.IMREAD_GRAYSCALE)
    reference = cv2.imread(str(ref), cv2.IMREAD_GRAYSCALE)
    assert corrected is not None and reference is not None
    inner = (slice(40, -40), slice(40, -40))
    assert np.abs(corrected.astype(float) - reference)[inner].mean() < 6.0


def test_bad_inputs(pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ref, img = pair
    out_img = tmp_path / "never.png"
    base = ["--reference", str(ref), "--focal-px", "650", "--output", str(out_img), "--json"]

    code, out, err = _run([*base, "--image", str(tmp_path / "missing.jpg")], capsys)
    assert code == 1 and "no such file" in err and out == ""

    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    code, out, err = _run([*base, "--image", str(corrupt)], capsys)
    assert code == 1 and "not a readable image" in err

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((100, 120), np.uint8))
    code, out, err = _run([*base, "--image", str(small)], capsys)
    assert code == 1 and "different cameras" in err

    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.full((50, 50), 255, np.uint8))
    code, out, err = _run([*base, "--image", str(img), "--mask", str(mask)], capsys)
    assert code == 1 and "mask is 50x50" in err

    site = tmp_path / "site.toml"
    site.write_text(SITE.format(w=800, fx=FX, fy=FY, cx=CX, cy=CY).replace("750.0", "700.0"))
    code, out, err = _run(["--reference", str(ref), "--image", str(img), "--site", str(site), "--camera",
                           "left", "--output", str(out_img)], capsys)
    assert code == 1 and "calibration is for 800x563" in err

    code, out, err = _run(["--reference", str(ref), "--image", str(img), "--site", str(site), "--camera",
                           "right"], capsys)
    assert code == 1 and "camera 'right'" in err

    code, out, err = _run(["--reference", str(ref), "--image", str(img)], capsys)
    assert code == 1 and "--focal-px" in err
    assert not out_img.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["ref.png", "img.png", "corrupt.jpg", "small.png", "mask.png", "site.toml"])


def test_rejected_pair_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_img = tmp_path / "never.png"
    code, out, err = _run(["--reference", str(DATA / "leuven/leuvenA.jpg"), "--image",
                           str(DATA / "leuven/leuvenB.jpg"), "--focal-px", str(FX), "--output", str(out_img),
                           "--json"], capsys)
    d = json.loads(out)
    # a rejection is not a success: exit 3 (the data refused), the report still on stdout, the reason on stderr
    assert code == 3 and d["verdict"] == "rejected" and d["reason"] and d["reason"] in err
    assert d["rotation_deg"]["omega"] is None
    assert not out_img.exists()


def _sidecar(station: str, name: str) -> str:
    from datetime import UTC, datetime

    from shared.wire import (
        CaptureSidecar,
        ClockState,
        Exposure,
        ImageFile,
        SensorReadings,
        dump_sidecar,
        make_capture_id,
    )

    when = datetime(2026, 5, 4, 10, 0, tzinfo=UTC)
    return dump_sidecar(CaptureSidecar(
        station_id=station, camera_id="cam", captured_at_utc=when,
        capture_id=make_capture_id(station, "cam", when, 1), monotonic_s=1.0,
        clock=ClockState(offset_s=0.0, synced=True), exposure=Exposure(iso=100, aperture_f=8.0, shutter_s=0.004,
                                                                        focal_length_mm=50.0),
        image=ImageFile(file_name=name, byte_size=1, sha256="0" * 64, width_px=751, height_px=563),
        sensors=SensorReadings(), software_version="test"))


def test_sidecars_of_different_stations_are_refused(pair: tuple[Path, Path],
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    ref, img = pair
    (ref.parent / "ref.png.json").write_text(_sidecar("left", "ref.png"))
    (img.parent / "img.png.json").write_text(_sidecar("right", "img.png"))
    code, out, err = _run(["--reference", str(ref), "--image", str(img), "--focal-px", "650", "--json"], capsys)
    assert code == 1 and "different cameras" in err and out == ""
    (img.parent / "img.png.json").write_text(_sidecar("left", "img.png"))
    code, out, _ = _run(["--reference", str(ref), "--image", str(img), "--focal-px", str(FX), "--json"], capsys)
    assert code == 0 and json.loads(out)["verdict"] == "ok"


def _with_exif(src: Path, dst: Path, serial: str, lens: str = "EF24mm f/2.8 IS USM") -> Path:
    """Re-save a picture as JPEG carrying a camera identity in its EXIF (as a DSLR writes it)."""
    from PIL import Image

    with Image.open(src) as im:
        exif = Image.Exif()
        exif[0x010F], exif[0x0110] = "Canon", "Canon EOS 2000D"
        exif.get_ifd(0x8769).update({0xA431: serial, 0xA434: lens})
        im.save(dst, quality=95, exif=exif)
    return dst


def test_exif_of_different_cameras_is_refused_and_nothing_written(
        pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ref, img = pair
    ref_j = _with_exif(ref, tmp_path / "ref.jpg", "233073018221")
    out_img = tmp_path / "never.png"
    base = ["--reference", str(ref_j), "--focal-px", str(FX), "--output", str(out_img), "--json"]
    other = _with_exif(img, tmp_path / "other.jpg", "153072060825")
    code, out, err = _run([*base, "--image", str(other)], capsys)
    assert code == 1 and out == "" and "different cameras" in err and "153072060825" in err
    lens = _with_exif(img, tmp_path / "lens.jpg", "233073018221", "EF35mm f/2 IS USM")
    code, out, err = _run([*base, "--image", str(lens)], capsys)
    assert code == 1 and "lens model" in err
    assert not out_img.exists()
    same = _with_exif(img, tmp_path / "same.jpg", "233073018221")
    code, out, _ = _run([*base, "--image", str(same)], capsys)
    assert code == 0 and json.loads(out)["verdict"] == "ok" and out_img.exists()


def test_empty_stable_mask_is_refused(pair: tuple[Path, Path], tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    ref, img = pair
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.zeros((563, 751), np.uint8))
    out_img = tmp_path / "never.png"
    code, out, err = _run(["--reference", str(ref), "--image", str(img), "--focal-px", str(FX), "--mask",
                           str(mask), "--output", str(out_img), "--json"], capsys)
    assert code == 1 and out == "" and "no stable" in err and not out_img.exists()
