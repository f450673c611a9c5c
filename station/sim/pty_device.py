"""Serial devices simulated on a pseudo-terminal: the sensor board and a GSM modem (tests, demo)."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty
from collections.abc import Callable

from shared.wire import SensorReadings
from station.hardware.sensors.base import format_line


class PtyDevice:
    """A thread answering lines written to the slave side; `port` is the path to open with pyserial."""

    def __init__(self, handler: Callable[[str], bytes | None], terminator: bytes = b"\n") -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.handler = handler
        self.terminator = terminator
        self.received: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="pty-device", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        buffer = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            buffer += data
            while True:
                cut = min((i for i in (buffer.find(b"\r"), buffer.find(b"\n")) if i >= 0), default=-1)
                if cut < 0:
                    break
                line, buffer = buffer[:cut].decode("ascii", errors="replace"), buffer[cut + 1:]
                if not line:
                    continue
                self.received.append(line)
                reply = self.handler(line)
                if reply:
                    os.write(self.master, reply)

    def close(self) -> None:
        """Stop the thread and close both ends."""
        self._stop.set()
        self._thread.join(2.0)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class SensorSim:
    """The sensor board: answers READ with a protocol line; can send garbage first or stay silent."""

    def __init__(self, readings: SensorReadings | None = None, garbage_lines: int = 0, silent: bool = False,
                 bad_checksum: bool = False) -> None:
        self.readings = readings or SensorReadings(battery_v=12.6, box_temperature_c=5.5,
                                                   camera_temperature_c=6.0, humidity_pct=45.0)
        self.garbage_lines = garbage_lines
        self.silent = silent
        self.bad_checksum = bad_checksum
        self.seq = 0
        self.device = PtyDevice(self._answer)
        self.port = self.device.port

    def _answer(self, line: str) -> bytes | None:
        if self.silent or line.strip() != "READ":
            return None
        self.seq += 1
        out = b"".join(b"\x00\xffnoise%d\x13\r\n" % i for i in range(self.garbage_lines))
        text = format_line(self.seq, self.readings)
        if self.bad_checksum:
            text = text[:-4] + ("00" if text[-4:-2] != "00" else "01") + "\r\n"
        return out + text.encode()

    def close(self) -> None:
        """Stop the simulator."""
        self.device.close()


class ModemSim:
    """A GSM modem answering the AT subset the station uses; echo on until ATE0; can go silent."""

    def __init__(self, csq: int = 18, creg: int = 1, operator: str | None = "SimNet",
                 clock: str = "26/12/12,10:05:00+04", silent: bool = False) -> None:
        self.csq, self.creg, self.operator, self.clock, self.silent = csq, creg, operator, clock, silent
        self.echo = True
        self.resets = 0
        self.device = PtyDevice(self._answer)
        self.port = self.device.port

    def _answer(self, line: str) -> bytes | None:
        if self.silent:
            return None
        cmd = line.strip().upper()
        reply: list[str]
        if cmd in ("AT", ""):
            reply = []
        elif cmd == "ATE0":
            self.echo = False
            reply = []
        elif cmd == "AT+CSQ":
            reply = [f"+CSQ: {self.csq},99"]
        elif cmd == "AT+CREG?":
            reply = [f"+CREG: 0,{self.creg}"]
        elif cmd == "AT+COPS?":
            reply = [f'+COPS: 0,0,"{self.operator}"' if self.operator else "+COPS: 0"]
        elif cmd == "AT+CCLK?":
            reply = [f'+CCLK: "{self.clock}"']
        elif cmd.startswith("AT+CFUN="):
            self.resets += 1
            reply = []
        else:
            return (line + "\r\n" if self.echo else "").encode() + b"\r\nERROR\r\n"
        text = (line + "\r\n" if self.echo else "") + "".join(f"\r\n{r}\r\n" for r in reply) + "\r\nOK\r\n"
        return text.encode()

    def close(self) -> None:
        """Stop the simulator."""
        self.device.close()
