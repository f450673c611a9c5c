"""Build the configured adapters: config picks the camera, sensors, modem and transport (tagged unions)."""

from __future__ import annotations

from shared.config.station import (
    FakeCamera as FakeCameraConfig,
)
from shared.config.station import (
    FolderTransportConfig,
    ModemSection,
    SerialDevice,
    StationConfig,
)
from shared.config.station import Gphoto2Camera as Gphoto2Config
from shared.config.station import TwinCamera as TwinConfig
from shared.errors import SlopewatchError
from station.hardware.camera.base import Camera
from station.hardware.modem.base import FakeModem, Modem, NoModem
from station.hardware.sensors.base import FakeSensors, NoSensors, SensorBoard
from station.transport import Transport


def make_camera(cfg: StationConfig) -> Camera:
    """The camera adapter named by [camera] type."""
    cam = cfg.camera
    if isinstance(cam, FakeCameraConfig):
        from station.hardware.camera.fake import FakeCamera

        return FakeCamera(cam)
    if isinstance(cam, Gphoto2Config):
        from station.hardware.camera.gphoto2 import Gphoto2Camera

        return Gphoto2Camera(cam)
    if isinstance(cam, TwinConfig):
        from station.hardware.camera.twin import TwinCameraAdapter

        return TwinCameraAdapter(cam, cfg.station_id)
    raise SlopewatchError(f"unknown camera type {cam!r}")


def camera_retries(cfg: StationConfig) -> tuple[int, float]:
    """(retries, delay) for the capture supervisor."""
    cam = cfg.camera
    if isinstance(cam, Gphoto2Config | FakeCameraConfig):
        return cam.retries, cam.retry_delay_s
    return 1, 1.0


def make_sensors(cfg: SerialDevice) -> SensorBoard:
    """The sensor board adapter."""
    if cfg.type == "serial":
        if not cfg.port:
            raise SlopewatchError("sensors.port is required when sensors.type = 'serial'")
        from station.hardware.sensors.serial import SerialSensorBoard

        return SerialSensorBoard(cfg.port, cfg.baud, cfg.timeout_s)
    return FakeSensors() if cfg.type == "fake" else NoSensors()


def make_modem(cfg: ModemSection) -> Modem:
    """The modem adapter."""
    if cfg.type == "serial":
        if not cfg.port:
            raise SlopewatchError("modem.port is required when modem.type = 'serial'")
        from station.hardware.modem.serial import AtModem

        return AtModem(cfg.port, cfg.baud, cfg.timeout_s)
    return FakeModem() if cfg.type == "fake" else NoModem()


def make_transport(cfg: StationConfig) -> Transport:
    """The upload transport; raise when none is configured."""
    transport = cfg.upload.transport
    if transport is None:
        raise SlopewatchError("upload.transport is not configured")
    if isinstance(transport, FolderTransportConfig):
        from station.transport_folder import FolderTransport

        return FolderTransport(transport.path)
    from station.transport_sftp import SftpTransport

    return SftpTransport(transport)
