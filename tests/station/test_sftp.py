"""SFTP upload against a real OpenSSH sshd: pinned host key, chroot, resume after link cuts, receipts."""

from __future__ import annotations

import json
import os
import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from shared.config.station import SftpTransportConfig, SpoolSection, UploadSection
from shared.fsutil import sha256_file
from shared.wire import load_sidecar
from station.sim.cutproxy import CutProxy
from station.sim.receipt_writer import process_inbox
from station.spool import Spool
from station.transport import TransportError
from station.transport_sftp import MAX_IN_FLIGHT, SftpTransport
from station.uploader import RateLimiter, Uploader, send_file
from tests.station.helpers import cli, store_fake_capture, wait_for, write_config
from tests.station.sshd_peer import USER, SshdPeer

pytestmark = pytest.mark.sshd


def sftp_config(peer: SshdPeer, port: int | None = None, known_hosts: Path | None = None) -> SftpTransportConfig:
    return SftpTransportConfig(type="sftp", host="127.0.0.1", port=port or peer.port, username=USER,
                               key_file=str(peer.client_key),
                               known_hosts_file=str(known_hosts or peer.known_hosts(port)),
                               remote_dir="inbox", timeout_s=5.0)


@pytest.fixture
def clean_inbox(sshd: SshdPeer) -> SshdPeer:
    for path in sshd.inbox.iterdir():
        if path.is_file():
            path.unlink()
    for path in (sshd.inbox / "receipts").iterdir():
        path.unlink()
    return sshd


def test_upload_lands_in_the_chroot_with_fsync_and_rename(clean_inbox: SshdPeer, tmp_path: Path) -> None:
    local = tmp_path / "pic.jpg"
    local.write_bytes(os.urandom(300_000))
    with SftpTransport(sftp_config(clean_inbox)) as transport:
        sent = send_file(transport, local, "pic.jpg", RateLimiter(None), threading.Event())
        assert transport.size("pic.jpg.part") is None
        # a second send finds the file complete and sends nothing
        assert send_file(transport, local, "pic.jpg", RateLimiter(None), threading.Event()) == 0
    assert sent == 300_000
    assert sha256_file(clean_inbox.inbox / "pic.jpg") == sha256_file(local)


def test_unknown_host_key_is_refused(clean_inbox: SshdPeer, tmp_path: Path) -> None:
    wrong = tmp_path / "known_hosts"
    wrong.write_text(f"[127.0.0.1]:{clean_inbox.port} ssh-ed25519 "
                     "AAAAC3NzaC1lZDI1NTE5AAAAIOMqqnkVzrm0SdG6UOoqKLsabgH5C9okWi0dh2l9GKJl\n")
    with pytest.raises(TransportError, match="host key"):
        SftpTransport(sftp_config(clean_inbox, known_hosts=wrong)).connect()
    empty = tmp_path / "empty_known_hosts"
    empty.write_text("")
    with pytest.raises(TransportError):
        SftpTransport(sftp_config(clean_inbox, known_hosts=empty)).connect()


def test_link_cut_every_256k_resumes_without_resending(clean_inbox: SshdPeer, tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", SpoolSection())
    captures = [store_fake_capture(spool, size=700_000, index=i) for i in range(2)]
    proxy = CutProxy(clean_inbox.port, cut_after_bytes=256 * 1024)
    try:
        cfg = UploadSection(transport=sftp_config(clean_inbox, port=proxy.port), backoff_initial_s=0.01,
                            backoff_max_s=0.01)
        uploader = Uploader(spool, lambda: SftpTransport(cfg.transport), cfg)  # type: ignore[arg-type]
        rounds = 0
        while len(list(clean_inbox.inbox.glob("*.json"))) < 2 and rounds < 40:
            uploader.run_round()
            rounds += 1
    finally:
        proxy.close()
    assert proxy.cuts >= 4
    for capture in captures:
        assert sha256_file(clean_inbox.inbox / capture.file_name) == capture.sha256
    payload = sum(c.byte_size + c.sidecar_path.stat().st_size for c in captures)
    # each cut may waste only what was in flight (MAX_IN_FLIGHT acked-later writes plus the one being sent)
    waste_per_cut = (MAX_IN_FLIGHT + 1) * 32768 + 65536
    assert payload <= uploader.bytes_sent_total <= payload + proxy.cuts * waste_per_cut
    process_inbox(clean_inbox.inbox, tmp_path / "archive")
    result = Uploader(spool, lambda: SftpTransport(sftp_config(clean_inbox)), UploadSection()).run_round()
    assert sorted(result.confirmed) == sorted(c.capture_id for c in captures)
    assert spool.captures() == []


def test_server_unreachable_backs_off_and_keeps_the_capture(clean_inbox: SshdPeer, tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", SpoolSection())
    capture = store_fake_capture(spool, size=1000)
    proxy = CutProxy(clean_inbox.port)
    proxy.down = True
    try:
        cfg = UploadSection(transport=sftp_config(clean_inbox, port=proxy.port), backoff_initial_s=1.0,
                            backoff_max_s=60.0)
        uploader = Uploader(spool, lambda: SftpTransport(cfg.transport), cfg)  # type: ignore[arg-type]
        for _ in range(3):
            assert uploader.run_round().error is not None
        assert uploader.failures == 3
        assert uploader.backoff_s() == 4.0
        for _ in range(6):  # a long outage: the delay stops growing at backoff_max_s
            assert uploader.run_round().error is not None
        assert uploader.backoff_s() == 60.0
        assert len(spool.captures()) == 1
        proxy.down = False  # the server is back: the next round delivers and the backoff resets
        assert uploader.run_round().uploaded == [capture.capture_id]
        assert uploader.failures == 0 and uploader.backoff_s() == 0.0
    finally:
        proxy.close()
    assert sha256_file(clean_inbox.inbox / capture.file_name) == capture.sha256


def test_daemon_uploads_over_sftp_and_deletes_after_the_receipt(
        clean_inbox: SshdPeer, tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    transport = sftp_config(clean_inbox).model_dump()
    config = write_config(tmp_path, upload={"poll_interval_s": 0.2, "transport": transport})
    start_daemon(config)
    out = json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)
    sidecar = clean_inbox.inbox / f"{out['capture_id']}.jpg.json"
    wait_for(sidecar.exists)
    assert (clean_inbox.inbox / f"{out['capture_id']}.jpg").stat().st_uid != 0  # written as the station user
    process_inbox(clean_inbox.inbox, tmp_path / "archive")
    wait_for(lambda: json.loads(cli(config, "queue", "list").stdout)["count"] == 0)
    assert sha256_file(tmp_path / "archive" / f"{out['capture_id']}.jpg") == load_sidecar(
        (tmp_path / "archive" / f"{out['capture_id']}.jpg.json").read_bytes()).image.sha256
