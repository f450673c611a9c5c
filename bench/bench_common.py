"""What several benches share: the machine they ran on, a served installation, and load runs against it."""

from __future__ import annotations

import json
import os
import platform
import re
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# the public data with ground truth: ../shared/data beside the checkout (two levels up from a worktree under
# ../wt/NAME), or where SLOPEWATCH_SHARED_DATA says
SHARED_DATA = Path(os.environ.get("SLOPEWATCH_SHARED_DATA") or next(
    (p / "shared" / "data" for p in (ROOT.parent, ROOT.parent.parent) if (p / "shared" / "data").is_dir()),
    ROOT.parent / "shared" / "data"))

SERVE = """
import sys, uvicorn
from server.api.app import create_app
from server.context import ServerContext
ctx = ServerContext.open(sys.argv[1], read_only_engine=True)
uvicorn.run(create_app(ctx), host="127.0.0.1", port=int(sys.argv[2]), log_level="warning", access_log=False)
"""



def run_child(script: str | Path, tree: Path, *args: str) -> dict[str, Any]:
    """Run a bench script with args in a fresh process, tree's code first on the path; its last line's JSON."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([sys.executable, str(Path(script).resolve()), *args], env=env, cwd=tree,
                          capture_output=True, text=True, timeout=3600, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{tree}: {' '.join(args)}: {proc.stderr.strip()[-3000:]}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def base_tree(rev: str) -> tuple[Path, str]:
    """A detached worktree of rev under /tmp (made once), and the commit it is at."""
    sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    tree = Path("/tmp") / f"slopewatch-base-{sha[:12]}"
    if not (tree / "server").is_dir():
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), sha], cwd=ROOT, check=True,
                       capture_output=True)
    return tree, sha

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


@contextmanager
def served(config: Path) -> Iterator[str]:
    """The server of a server.toml in its own uvicorn process (read-only engine); yields its base URL once healthy."""
    import httpx

    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    server = subprocess.Popen([sys.executable, "-c", SERVE, str(config), str(port)], env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(200):
            try:
                httpx.get(f"{base}/health", timeout=1).raise_for_status()
                break
            except httpx.HTTPError:
                time.sleep(0.1)
        yield base
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def median_of(runs: list[dict[str, float]]) -> dict[str, Any]:
    """Each figure's median over the runs, with the runs themselves."""
    return {**{key: statistics.median(r[key] for r in runs) for key in runs[0]}, "runs": runs}


def repeat(run: Callable[[], dict[str, float]], times: int, label: str) -> dict[str, Any]:
    """Run a load test several times; print and return the medians."""
    result = median_of([run() for _ in range(times)])
    print(label, {k: round(v, 2) for k, v in result.items() if k != "runs"}, flush=True)
    return result
