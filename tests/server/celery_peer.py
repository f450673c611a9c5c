"""The real RabbitMQ peer and real `slopewatch server worker` subprocesses for the Celery executor's tests."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from tests.support.peers import require_peer

AMQP_URL = os.environ.get("SLOPEWATCH_TEST_AMQP_URL", "amqp://guest:guest@127.0.0.1:5672//")
CLI = [sys.executable, "-c", "import sys; from shared.cli import main; sys.exit(main())", "server"]
ROOT = Path(__file__).resolve().parents[2]


def rabbitmq_available() -> bool:
    """True when the broker at AMQP_URL accepts a connection."""
    from server.processing.dispatch import broker_reachable
    return broker_reachable(AMQP_URL)


@contextmanager
def private_queue() -> Iterator[str]:
    """A queue name of its own for one test (deleted afterwards), so that tests never share messages."""
    require_peer(rabbitmq_available(), "RabbitMQ on 127.0.0.1:5672")
    name = f"slopewatch.test.{uuid.uuid4().hex[:12]}"
    try:
        yield name
    finally:
        from server.processing.dispatch import delete_queue
        delete_queue(AMQP_URL, name)


def celery_processing(queue: str, **extra: object) -> dict[str, object]:
    """The [processing] section of a Celery-executor test server."""
    return {"executor": "celery", "broker_url": AMQP_URL, "broker_queue": queue, **extra}


def start_worker(config: Path, hostname: str, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """`slopewatch server worker --hostname H` as a subprocess (its own process group), stderr to a file."""
    full_env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    with open(config.parent / f"worker-{hostname}.stderr", "ab") as err:
        return subprocess.Popen([*CLI, "worker", "--config", str(config), "--hostname", hostname], env=full_env,
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)


def stop_workers(procs: list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM each worker's process group, then SIGKILL what is left after 20 s."""
    for proc in procs:
        _signal_group(proc, signal.SIGCONT)
        _signal_group(proc, signal.SIGTERM)
    end = time.monotonic() + 20
    for proc in procs:
        try:
            proc.wait(timeout=max(end - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            _signal_group(proc, signal.SIGKILL)
            proc.wait(timeout=10)


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    with suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    """Poll until predicate() holds; AssertionError naming what did not happen in time."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(poll_s)
    raise AssertionError(f"{what}: not reached within {timeout_s:g} s")
