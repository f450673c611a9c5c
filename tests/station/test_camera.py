"""Camera: escalation rules, hard timeout on a hanging shot, the real libgphoto2 with no camera, twin replay."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from shared.config.station import FakeCamera as FakeCameraConfig
from shared.config.station import Gphoto2Camera as Gphoto2Config
from shared.config.station import TwinCamera as TwinConfig
from station.hardware.camera.base import CameraFault, classify_gphoto2, jpeg_size
from station.hardware.camera.fake import FakeCamera, fake_jpeg
from station.hardware.camera.gphoto2 import Gphoto2Camera
from station.hardware.camera.supervisor import CaptureSupervisor, plan_next
from station.hardware.camera.twin import TwinCameraAdapter


@pytest.mark.parametrize(("kind", "retries", "reset", "cycle", "expected"), [
    ("busy", 2, False, False, "retry"),
    ("busy", 0, False, False, "usb_reset"),
    ("timeout", 0, True, False, "power_cycle"),
    ("io", 2, False, False, "usb_reset"),        # I/O goes straight to a reset
    ("not_found", 2, True, False, "power_cycle"),
    ("io", 0, True, True, "give_up"),
    ("unsupported", 2, False, False, "give_up"),
])
def test_escalation_table(kind: str, retries: int, reset: bool, cycle: bool, expected: str) -> None:
    assert plan_next(kind, retries, reset, cycle) == expected  # type: ignore[arg-type]


@pytest.mark.parametrize(("code", "kind"), [(-52, "usb"), (-53, "usb"), (-110, "busy"), (-7, "io"),
                                            (-10, "timeout"), (-105, "not_found"), (-1, "unknown")])
def test_gphoto2_codes(code: int, kind: str) -> None:
    assert classify_gphoto2(code) == kind


def fake(faults: list[str], **extra: object) -> FakeCamera:
    return FakeCamera(FakeCameraConfig(type="fake", faults=faults, image_bytes=2000, **extra),  # type: ignore[arg-type]
                      in_process=True)


def test_busy_then_ok_is_retried(tmp_path: Path) -> None:
    camera = fake(["busy", "busy"])
    report = CaptureSupervisor(camera, retries=2, retry_delay_s=0).shoot(tmp_path / "a.img")
    assert report.ok and report.steps == ["shot", "retry", "retry"]
    assert jpeg_size(tmp_path / "a.img") == (640, 480)


def test_io_errors_escalate_to_reset_then_power_cycle_then_report(tmp_path: Path) -> None:
    camera = fake(["io", "io", "io", "io"])
    supervisor = CaptureSupervisor(camera, retries=2, retry_delay_s=0)
    report = supervisor.shoot(tmp_path / "a.img")
    assert not report.ok
    assert report.steps == ["shot", "usb_reset", "power_cycle"]
    assert camera.resets == ["usb_reset", "power_cycle"]
    assert supervisor.lost
    # the next scheduled shot works again and the camera is reported back
    assert supervisor.shoot(tmp_path / "b.img").ok and not supervisor.lost


def test_hanging_shot_is_killed_by_the_hard_timeout(tmp_path: Path) -> None:
    camera = FakeCamera(FakeCameraConfig(type="fake", faults=["hang"], capture_timeout_s=1.0, image_bytes=500))
    with pytest.raises(CameraFault) as info:
        camera.capture(tmp_path / "a.img")
    assert info.value.kind == "timeout"
    camera.capture(tmp_path / "b.img")  # the next shot (child process) succeeds
    assert (tmp_path / "b.img").stat().st_size == 500


def _children() -> list[str]:
    """Command lines of this process's live child processes."""
    import os

    out = []
    for entry in Path("/proc").iterdir():
        try:
            stat = (entry / "stat").read_text()
            if entry.name.isdigit() and int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid() \
                    and stat.rsplit(")", 1)[1].split()[0] != "Z":
                out.append((entry / "cmdline").read_bytes().replace(b"\0", b" ").decode())
        except (OSError, ValueError, IndexError):
            continue
    return out


def test_no_helper_process_stays_between_shots(tmp_path: Path) -> None:
    """An idle box holds no forkserver or resource tracker (~47 MB RSS) between shots; shots still work."""
    camera = FakeCamera(FakeCameraConfig(type="fake", image_bytes=700))
    for name in ("a.img", "b.img"):
        camera.capture(tmp_path / name)
        assert (tmp_path / name).stat().st_size == 700
        assert not [c for c in _children() if "multiprocessing" in c], _children()


def test_real_libgphoto2_without_a_camera_is_classified(tmp_path: Path) -> None:
    camera = Gphoto2Camera(Gphoto2Config(type="gphoto2", capture_timeout_s=30))
    with pytest.raises(CameraFault) as info:
        camera.capture(tmp_path / "a.img")
    assert info.value.kind in ("not_found", "usb")  # -105 model not found on a box with no DSLR
    assert not camera.usb_reset() and not camera.power_cycle()  # nothing configured


def test_power_cycle_hook_runs_the_configured_command(tmp_path: Path) -> None:
    marker = tmp_path / "cycled"
    camera = Gphoto2Camera(Gphoto2Config(type="gphoto2", power_cycle_command=["touch", str(marker)],
                                         power_cycle_wait_s=0))
    assert camera.power_cycle() and marker.exists()


def test_fake_jpeg_header_is_parsed() -> None:
    data = fake_jpeg(5616, 3744, 1000, seed=1)
    assert len(data) == 1000 and data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"


def test_twin_adapter_replays_rendered_pictures(tmp_path: Path) -> None:
    twin = tmp_path / "twin" / "epochs"
    for index in range(2):
        folder = twin / f"{index:03d}"
        folder.mkdir(parents=True)
        (folder / "left.jpg").write_bytes(fake_jpeg(100 + index, 50, 400, seed=index))
        (folder / "right.jpg").write_bytes(fake_jpeg(7, 7, 400, seed=9))
    camera = TwinCameraAdapter(TwinConfig(type="twin", twin_dir=str(tmp_path / "twin"), camera="left"), "left")
    widths = [camera.capture(tmp_path / f"{i}.jpg").width_px for i in range(3)]
    assert widths == [100, 101, 100]
    shutil.rmtree(tmp_path / "twin")
    with pytest.raises(CameraFault, match="does not exist"):
        camera.capture(tmp_path / "x.jpg")


def test_twin_adapter_renders_through_the_twin_api_in_a_worker(tmp_path: Path) -> None:
    pytest.importorskip("numpy")
    api = pytest.importorskip("shared.twin.api")
    from shared.twin.config import scenario_config

    (tmp_path / "twin").mkdir()  # the adapter renders on demand from the twin config alone
    (tmp_path / "twin" / api.TWIN_FILE).write_text(scenario_config("saxe", seed=3, epochs=1, scale=0.05)
                                                   .model_dump_json())
    camera = TwinCameraAdapter(TwinConfig(type="twin", twin_dir=str(tmp_path / "twin"), camera="right",
                                          epoch_every_s=3600.0), "right")
    try:
        info = camera.capture(tmp_path / "a.jpg")
        again = camera.capture(tmp_path / "b.jpg")
    finally:
        camera.close()
    assert jpeg_size(tmp_path / "a.jpg") == (info.width_px, info.height_px) == (again.width_px, again.height_px)
    assert info.exposure.focal_length_mm > 0


def test_a_stopping_daemon_gives_up_instead_of_escalating(tmp_path: Path) -> None:
    import threading

    stop = threading.Event()
    stop.set()
    camera = fake(["busy", "busy"])
    report = CaptureSupervisor(camera, retries=2, retry_delay_s=0, stop=stop).shoot(tmp_path / "a.img")
    assert not report.ok and report.steps == ["shot"] and camera.resets == []


def test_real_libgphoto2_directory_camlib_reaches_the_shot_and_reports_unsupported(tmp_path: Path) -> None:
    """The 'Directory Browse' camlib opens a folder as a camera: init works, capture/config raise -6."""
    card = tmp_path / "card"
    card.mkdir()
    (card / "IMG_0001.JPG").write_bytes(fake_jpeg(64, 48, 500, seed=2))
    camera = Gphoto2Camera(Gphoto2Config(type="gphoto2", model="Directory Browse", port=f"disk:{card}",
                                         capture_timeout_s=30))
    with pytest.raises(CameraFault) as info:
        camera.capture(tmp_path / "a.img")
    assert (info.value.kind, info.value.code) == ("unsupported", -6)
    report = CaptureSupervisor(camera, retries=2, retry_delay_s=0).shoot(tmp_path / "b.img")
    assert report.steps == ["shot"] and report.faults == ["unsupported"]  # no point retrying or resetting


class _FakeGp:
    """Stands in for the gphoto2 module (there is no DSLR here): a widget tree that records what is set."""

    GP_CAPTURE_IMAGE = 0
    GP_FILE_TYPE_NORMAL = 1

    class GPhoto2Error(Exception):
        code = -1

    def __init__(self, widgets: list[str], jpeg: bytes) -> None:
        self.values: dict[str, str] = {}
        self.widgets, self.jpeg = widgets, jpeg
        gp = self

        class Widget:
            def __init__(self, name: str) -> None:
                self.name = name

            def set_value(self, value: str) -> None:
                gp.values[self.name] = value

            def get_value(self) -> str:
                return gp.values.get(self.name, "1/250")

        class Config:
            def get_child_by_name(self, name: str) -> Widget:
                if name not in gp.widgets:
                    raise gp.GPhoto2Error(name)
                return Widget(name)

        class Path:
            folder, name = "/store", "IMG_0001.JPG"

        class File:
            def save(self, path: str) -> None:
                Path_(path).write_bytes(gp.jpeg)

        class Info:
            class file:  # the gphoto2 attribute name
                size = len(gp.jpeg)

        class Camera:
            def init(self) -> None: ...
            def exit(self) -> None: ...
            def get_config(self) -> Config: return Config()
            def set_config(self, config: Config) -> None: gp.values["_applied"] = "yes"
            def capture(self, kind: int) -> type[Path]: return Path
            def file_get(self, folder: str, name: str, kind: int) -> File: return File()
            def file_get_info(self, folder: str, name: str) -> type[Info]: return Info
            def file_delete(self, folder: str, name: str) -> None: gp.values["_deleted"] = name

        Path_ = __import__("pathlib").Path
        self.Camera = Camera


@pytest.mark.parametrize(("widgets", "quality", "expected"), [
    (["iso", "aperture", "imageformat", "imagequality"], "Fine",
     {"iso": "100", "aperture": "8", "imageformat": "Large Fine JPEG", "imagequality": "Fine"}),
    (["iso", "f-number", "imagequality"], None, {"iso": "100", "f-number": "8", "imagequality": "Large Fine JPEG"}),
    (["iso", "aperture", "imageformat", "jpegquality"], "Normal",
     {"iso": "100", "aperture": "8", "imageformat": "Large Fine JPEG", "jpegquality": "Normal"}),
])
def test_gphoto2_shot_applies_the_configured_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      widgets: list[str], quality: str | None,
                                                      expected: dict[str, str]) -> None:
    import sys

    from station.hardware.camera.gphoto2 import _gphoto2_shot

    gp = _FakeGp(widgets, fake_jpeg(640, 480, 3000, 1))
    monkeypatch.setitem(sys.modules, "gphoto2", gp)  # type: ignore[arg-type]
    cfg = Gphoto2Config(type="gphoto2", image_quality=quality)
    result = _gphoto2_shot(cfg, str(tmp_path / "shot.jpg"))
    assert {k: v for k, v in gp.values.items() if not k.startswith("_")} == expected
    assert gp.values["_applied"] == "yes" and gp.values["_deleted"] == "IMG_0001.JPG"
    assert (tmp_path / "shot.jpg").read_bytes() == gp.jpeg and result["media_type"] == "image/jpeg"
