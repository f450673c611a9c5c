"""Station soak: captures through random kill -9s and link cuts; bytes-sent ratio with a cut every 2 MB;
idle RSS and CPU of the daemon. Writes bench/reports/station_soak.{json,md}.

    /work/venv/bin/python bench/station_soak.py --captures 200 --image-bytes 400000

Needs root and openssh-server (a real sshd on loopback, chrooted inbox, as in tests/station).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import tomli_w

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared.config.station import SftpTransportConfig, SpoolSection, UploadSection  # noqa: E402
from shared.fsutil import sha256_file  # noqa: E402
from shared.wire import load_sidecar  # noqa: E402
from station.control import Paths, submit_request  # noqa: E402
from station.sim.cutproxy import CutProxy  # noqa: E402
from station.sim.receipt_writer import process_inbox  # noqa: E402
from station.spool import Spool  # noqa: E402
from station.transport_sftp import SftpTransport  # noqa: E402
from station.uploader import Uploader  # noqa: E402
from tests.station.helpers import store_fake_capture  # noqa: E402
from tests.station.sshd_peer import USER, SshdPeer, start_sshd  # noqa: E402


def station_config(base: Path, peer: SshdPeer, port: int, image_bytes: int, fast_poll: bool = True) -> Path:
    cfg: dict[str, Any] = {
        "station_id": "left", "spool_dir": str(base / "spool"), "state_dir": str(base / "state"),
        "camera": {"type": "fake", "image_bytes": image_bytes, "capture_timeout_s": 20},
        "schedule": {"capture_cron": "0 0 1 1 *"}, "clock": {"enabled": False}, "sensors": {"type": "fake"},
        "upload": {"poll_interval_s": 0.2, "receipt_wait_s": 30, "backoff_initial_s": 0.2, "backoff_max_s": 1.0,
                   "transport": {"type": "sftp", "host": "127.0.0.1", "port": port, "username": USER,
                                 "key_file": str(peer.client_key),
                                 "known_hosts_file": str(peer.known_hosts(port)), "remote_dir": "inbox",
                                 "timeout_s": 5.0}},
    }
    if not fast_poll:  # the production poll interval
        del cfg["upload"]["poll_interval_s"]
    path = base / "station.toml"
    path.write_text(tomli_w.dumps(cfg))
    return path


def start(config: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "shared.cli", "station", "run", "--config", str(config)],
                            cwd=ROOT, stderr=subprocess.DEVNULL)


def soak(peer: SshdPeer, base: Path, captures: int, image_bytes: int, seed: int) -> dict[str, Any]:
    """Request captures while killing the daemon at random moments; the link is cut every 2 MB."""
    rng = random.Random(seed)
    proxy = CutProxy(peer.port, cut_after_bytes=2 * 1024 * 1024)
    config = station_config(base, peer, proxy.port, image_bytes)
    paths = Paths(base / "state")
    queue = base / "spool" / "queue"
    archive = base / "archive"
    observed: set[str] = set()
    stop = threading.Event()
    receipts: dict[str, int] = {}

    def server() -> None:
        while not stop.is_set():
            for receipt in process_inbox(peer.inbox, archive):
                receipts[receipt.status] = receipts.get(receipt.status, 0) + 1
            stop.wait(0.3)

    def watch() -> None:
        while not stop.is_set():
            if queue.is_dir():
                for name in os.listdir(queue):
                    if name.endswith(".jpg.json") and not name.startswith("."):
                        observed.add(name[: -len(".jpg.json")])
            stop.wait(0.02)

    threads = [threading.Thread(target=server, daemon=True), threading.Thread(target=watch, daemon=True)]
    for thread in threads:
        thread.start()
    kills = 0
    requested = 0
    started = time.monotonic()
    proc = start(config)
    try:
        while requested < captures:
            time.sleep(0.3)
            if proc.poll() is None and paths.pid.exists():
                submit_request(paths, "capture-now", force=True)
                requested += 1
            if rng.random() < 0.08:
                time.sleep(rng.uniform(0.0, 0.6))
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                kills += 1
                proc = start(config)
        requests_done = time.monotonic()
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            time.sleep(0.5)
            pending = [n for n in os.listdir(queue) if not n.startswith(".")] if queue.is_dir() else []
            requests = [n for n in os.listdir(paths.requests)
                        if not n.endswith(".result.json") and not n.startswith(".")]
            if not pending and not requests:
                break
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        stop.set()
        for thread in threads:
            thread.join(5)
        if proc.poll() is None:
            proc.kill()
        proxy.close()
    for receipt in process_inbox(peer.inbox, archive):
        receipts[receipt.status] = receipts.get(receipt.status, 0) + 1
    archived = {}
    corrupt = 0
    for side in archive.glob("*.jpg.json"):
        sidecar = load_sidecar(side.read_bytes())
        archived[sidecar.capture_id] = sidecar
        if sha256_file(archive / sidecar.image.file_name) != sidecar.image.sha256:
            corrupt += 1
    orphans = len(list((base / "spool" / "orphans").iterdir())) if (base / "spool" / "orphans").exists() else 0
    return {
        "captures_requested": requested, "kills": kills, "link_cuts": proxy.cuts,
        "captures_stored_on_server": len(archived), "observed_in_spool": len(observed),
        "lost": len(observed - set(archived)), "corrupt": corrupt,
        "duplicated_on_server": len(list(archive.glob("*.jpg"))) - len(archived),
        "duplicate_deliveries_receipted": receipts.get("duplicate", 0), "receipts": receipts,
        "orphans_kept": orphans,
        "seconds": round(time.monotonic() - started, 1),
        "request_phase_s": round(requests_done - started, 1),
        "extra_captures_from_rerun_requests": max(0, len(observed) - requested),
        "requests_never_captured": max(0, requested - len(observed)),
    }


def cut_ratio(peer: SshdPeer, base: Path, files: int, file_bytes: int, cut_bytes: int | None) -> dict[str, Any]:
    """Payload bytes handed to the link / payload bytes, uploading `files` pictures."""
    spool = Spool(base / f"ratio-{cut_bytes}", SpoolSection())
    caps = [store_fake_capture(spool, size=file_bytes, index=i) for i in range(files)]
    proxy = CutProxy(peer.port, cut_after_bytes=cut_bytes)
    cfg = SftpTransportConfig(type="sftp", host="127.0.0.1", port=proxy.port, username=USER,
                              key_file=str(peer.client_key), known_hosts_file=str(peer.known_hosts(proxy.port)),
                              remote_dir="inbox", timeout_s=5.0)
    upload = UploadSection(backoff_initial_s=0.01, backoff_max_s=0.01)
    uploader = Uploader(spool, lambda: SftpTransport(cfg), upload)
    t0 = time.monotonic()
    for _ in range(200):
        if uploader.run_round().error is None:
            break
    seconds = time.monotonic() - t0
    proxy.close()
    payload = sum(c.byte_size + c.sidecar_path.stat().st_size for c in caps)
    ok = all(sha256_file(peer.inbox / c.file_name) == c.sha256 for c in caps)
    for c in caps:
        (peer.inbox / c.file_name).unlink()
        (peer.inbox / (c.file_name + ".json")).unlink()
    return {"cut_every_bytes": cut_bytes, "payload_bytes": payload, "bytes_sent": uploader.bytes_sent_total,
            "ratio": round(uploader.bytes_sent_total / payload, 4), "cuts": proxy.cuts, "intact": ok,
            "seconds": round(seconds, 2)}


def _tree_rss_kb(pid: int) -> tuple[int, int]:
    """VmRSS of a process and the sum over it and all its descendants (kB), with the descendant count."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        for child, p in parents.items():
            if p == parent and child not in tree:
                tree.add(child)
                frontier.append(child)
    total = 0
    for member in tree:
        try:
            with open(f"/proc/{member}/status") as handle:
                total += next(int(line.split()[1]) for line in handle if line.startswith("VmRSS"))
        except (OSError, StopIteration):
            continue
    return total, len(tree) - 1


def idle(base: Path, peer: SshdPeer, seconds: float, windows: int) -> dict[str, Any]:
    """RSS (the daemon and its children) and CPU share of an idle daemon, after one shot was taken and uploaded."""
    (base / "idle").mkdir()
    config = station_config(base / "idle", peer, peer.port, 1000, fast_poll=False)
    proc = start(config)
    time.sleep(5.0)
    shot = subprocess.run([sys.executable, "-m", "shared.cli", "station", "capture-now", "--config", str(config),
                           "--wait-s", "30"], cwd=ROOT, capture_output=True, text=True, check=False)
    queue = base / "idle" / "spool" / "queue"
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:  # the server's part: receipts for what arrived, until the spool is empty
        process_inbox(peer.inbox, base / "idle" / "archive")
        if queue.is_dir() and not [n for n in os.listdir(queue) if not n.startswith(".")]:
            break
        time.sleep(0.5)
    time.sleep(5.0)
    tick = os.sysconf("SC_CLK_TCK")
    cpu = []
    for _ in range(windows):
        with open(f"/proc/{proc.pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        before, t0 = int(fields[11]) + int(fields[12]), time.monotonic()
        time.sleep(seconds)
        with open(f"/proc/{proc.pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        cpu.append((int(fields[11]) + int(fields[12]) - before) / tick / (time.monotonic() - t0) * 100)
    with open(f"/proc/{proc.pid}/status") as handle:
        rss_kb = next(int(line.split()[1]) for line in handle if line.startswith("VmRSS"))
    tree_kb, children = _tree_rss_kb(proc.pid)
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)
    return {"rss_mb": round(rss_kb / 1024, 1), "tree_rss_mb": round(tree_kb / 1024, 1), "children": children,
            "shot_before_idle": shot.returncode == 0, "cpu_pct_median": round(statistics.median(cpu), 3),
            "cpu_pct_windows": [round(c, 3) for c in cpu], "window_s": seconds}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--captures", type=int, default=200)
    parser.add_argument("--image-bytes", type=int, default=400_000)
    parser.add_argument("--ratio-files", type=int, default=4)
    parser.add_argument("--ratio-file-bytes", type=int, default=5_000_000)
    parser.add_argument("--idle-window-s", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", default=str(ROOT / "bench" / "reports" / "station_soak"))
    parser.add_argument("--idle-only", action="store_true", help="measure the idle daemon only (printed, no report)")
    args = parser.parse_args()
    if args.idle_only:
        base = Path(tempfile.mkdtemp(prefix="sw-soak-"))
        base.chmod(0o755)
        peer = start_sshd(base / "peer")
        try:
            print(json.dumps(idle(base, peer, args.idle_window_s, 3), indent=2))
        finally:
            peer.stop()
        return 0
    base = Path(tempfile.mkdtemp(prefix="sw-soak-"))
    base.chmod(0o755)
    peer = start_sshd(base / "peer")
    try:
        report: dict[str, Any] = {
            "format_version": 1, "bench": "station_soak",
            "machine": {"cpus": os.cpu_count(), "cpu": platform.processor() or platform.machine(),
                        "python": platform.python_version(), "kernel": platform.release()},
            "inputs": vars(args),
            "ratio": [cut_ratio(peer, base, args.ratio_files, args.ratio_file_bytes, None),
                      cut_ratio(peer, base, args.ratio_files, args.ratio_file_bytes, 2 * 1024 * 1024)],
            "idle": idle(base, peer, args.idle_window_s, 3),
            "soak": soak(peer, base, args.captures, args.image_bytes, args.seed),
        }
    finally:
        peer.stop()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    s, r, i = report["soak"], report["ratio"], report["idle"]
    md = [
        "# Station soak", "",
        f"Machine: {report['machine']}. Inputs: {report['inputs']}.", "",
        "## Captures through kill -9 and link cuts (real sshd, chrooted inbox, cut every 2 MB)", "",
        "| requested | kills | link cuts | on server | lost | duplicated | corrupt | dup. deliveries | orphans |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {s['captures_requested']} | {s['kills']} | {s['link_cuts']} | {s['captures_stored_on_server']} | "
        f"{s['lost']} | {s['duplicated_on_server']} | {s['corrupt']} | {s['duplicate_deliveries_receipted']} | "
        f"{s['orphans_kept']} |", "",
        f"Operator requests survive kill -9 until answered, so a request whose shot was stored but not yet "
        f"answered runs again: {s['extra_captures_from_rerun_requests']} extra captures; requests never captured: "
        f"{s['requests_never_captured']}. Wall time {s['seconds']} s (request phase {s['request_phase_s']} s).",
        "", "## Bytes handed to the link / payload", "",
        "| link | payload bytes | bytes sent | ratio | cuts | intact | seconds |", "|---|---|---|---|---|---|---|",
        *[f"| {'no cuts' if x['cut_every_bytes'] is None else 'cut every 2 MiB'} | {x['payload_bytes']} | "
          f"{x['bytes_sent']} | {x['ratio']} | {x['cuts']} | {x['intact']} | {x['seconds']} |" for x in r],
        "", "## Idle daemon", "",
        f"After one shot taken and uploaded (ok: {i['shot_before_idle']}): RSS {i['rss_mb']} MB, "
        f"{i['tree_rss_mb']} MB with its {i['children']} child processes; "
        f"CPU median {i['cpu_pct_median']} % over {len(i['cpu_pct_windows'])} windows of "
        f"{i['window_s']} s ({i['cpu_pct_windows']}).", "",
    ]
    out.with_suffix(".md").write_text("\n".join(md))
    print(json.dumps(report, indent=2))
    return 0 if s["lost"] == 0 and s["corrupt"] == 0 and s["duplicated_on_server"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
