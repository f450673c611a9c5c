"""Escalation for failed shots: retry, USB reset, power cycle, then report and carry on."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from shared.log import get_logger
from station.hardware.camera.base import Camera, CameraFault, CaptureInfo, FaultKind

log = get_logger("station.camera")

# Kinds that go straight to a USB reset instead of plain retries; kinds not worth retrying at all.
_RESET_FIRST: frozenset[FaultKind] = frozenset({"usb", "io", "not_found"})
_HOPELESS: frozenset[FaultKind] = frozenset({"unsupported"})
# A full spool volume is no camera fault: no retry, reset or power cycle, and the camera is not "lost".
DISK_FULL: FaultKind = "disk_full"


@dataclass
class ShotReport:
    """How one scheduled capture went: the steps taken and the final fault, if any."""

    ok: bool
    steps: list[str] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    info: CaptureInfo | None = None

    @property
    def last_fault(self) -> str | None:
        """The fault that ended a failed capture."""
        return self.faults[-1] if self.faults else None


def plan_next(kind: FaultKind, retries_left: int, reset_done: bool, cycle_done: bool) -> str:
    """Pure escalation rule: the next step after a fault ('retry', 'usb_reset', 'power_cycle', 'give_up',
    or 'spool_write' when the picture could not be written to the spool)."""
    if kind == DISK_FULL:
        return "spool_write"
    if kind in _HOPELESS:
        return "give_up"
    if retries_left > 0 and kind not in _RESET_FIRST:
        return "retry"
    if not reset_done:
        return "usb_reset"
    if not cycle_done:
        return "power_cycle"
    return "give_up"


class CaptureSupervisor:
    """Wraps a Camera; logs once when the camera is lost and once when it is back."""

    def __init__(self, camera: Camera, retries: int, retry_delay_s: float,
                 stop: threading.Event | None = None, escalate: bool = True) -> None:
        """`escalate=False` (station check): report the first fault as it is, no retry, reset or power cycle."""
        self.escalate = escalate
        self.camera = camera
        self.retries = retries
        self.retry_delay_s = retry_delay_s
        self.stop = stop or threading.Event()
        self.lost = False

    def shoot(self, out_path: Path, disk_full: Callable[[], bool] | None = None) -> ShotReport:
        """Try to capture, escalating on faults; never raises CameraFault.

        `disk_full` is asked after any other fault (a camera library that reports a failed file write as a
        generic error): when it says the spool volume is full the fault is taken as `disk_full`.
        """
        report = ShotReport(ok=False)
        retries_left, reset_done, cycle_done = self.retries, False, False
        step = "shot"
        while True:
            report.steps.append(step)
            try:
                report.info = self.camera.capture(out_path)
                report.ok = True
                if self.lost:
                    log.info("camera_back", camera_id=self.camera.camera_id, after_steps=len(report.steps))
                    self.lost = False
                return report
            except CameraFault as fault:
                kind: FaultKind = fault.kind
                if kind != DISK_FULL and disk_full is not None and disk_full():
                    kind = DISK_FULL
                report.faults.append(kind)
                nxt = plan_next(kind, retries_left, reset_done, cycle_done)
                if nxt != "spool_write" and (self.stop.is_set() or not self.escalate):
                    nxt = "give_up"
                log.warning("shot_failed", kind=kind, code=fault.code, next=nxt, message=fault.message)
            if nxt == "spool_write":
                return report
            if nxt == "retry":
                retries_left -= 1
                if self.stop.wait(self.retry_delay_s):
                    report.steps.append("stopping")
                    return report
            elif nxt == "usb_reset":
                reset_done = True
                self.camera.usb_reset()
            elif nxt == "power_cycle":
                cycle_done = True
                self.camera.power_cycle()
            else:
                if not self.lost and self.escalate:
                    log.error("camera_lost", camera_id=self.camera.camera_id, faults=",".join(report.faults))
                    self.lost = True
                return report
            step = nxt
