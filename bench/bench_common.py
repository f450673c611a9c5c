"""What several benches share: the machine they ran on, a free local port, and one wrk run."""

from __future__ import annotations

import os
import platform
import re
import socket
import subprocess
from pathlib import Path
from typing import Any


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine(**versions: str) -> dict[str, Any]:
    """Where the bench ran: CPUs, their model, the platform, Python, and the given library versions."""
    return {"cpus": os.cpu_count(), "cpu": cpu_model(), "platform": platform.platform(),
            "python": platform.python_version(), **versions}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wrk_ms(text: str, label: str) -> float:
    """One latency percentile of wrk's --latency output, in ms."""
    m = re.search(rf"^\s+{label}%?\s+([\d.]+)(us|ms|s)\s*$", text, re.M)
    if not m:
        raise RuntimeError(f"no {label} in wrk output:\n{text}")
    value, unit = float(m.group(1)), m.group(2)
    return value / 1000.0 if unit == "us" else value * 1000.0 if unit == "s" else value


def run_wrk(url: str, headers: list[str], clients: int, duration_s: float, threads: int = 1) -> dict[str, float]:
    """One wrk run: latency percentiles (ms), requests/s, non-2xx count."""
    argv = ["wrk", f"-t{threads}", f"-c{clients}", f"-d{duration_s:g}s", "--latency"]
    for h in headers:
        argv += ["-H", h]
    out = subprocess.run([*argv, url], capture_output=True, text=True, check=True).stdout
    rps = re.search(r"Requests/sec:\s+([\d.]+)", out)
    if rps is None:
        raise RuntimeError(f"no Requests/sec in wrk output:\n{out}")
    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return {"p50_ms": _wrk_ms(out, "50"), "p90_ms": _wrk_ms(out, "90"), "p99_ms": _wrk_ms(out, "99"),
            "requests_per_s": float(rps.group(1)), "non_2xx": float(errors.group(1)) if errors else 0.0}
