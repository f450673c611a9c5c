"""`slopewatch demo` end to end: twin stations, ingest, processing, alert mail, and a summary against truth."""

from __future__ import annotations

import email
import re
import shutil
import subprocess
import sys
from email import policy
from pathlib import Path

import pytest

POINT_LINE = re.compile(r"^\s+(lobe\d+-\d+): measured ([\d.]+) m, true ([\d.]+) m, error (-?[\d.]+) m$")


@pytest.mark.timeout(900)
def test_demo_measures_the_lobe_and_mails_the_alert(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "shared.cli", "demo", "--out", str(out), "--epochs", "4",
                           "--timeout-s", "800"], capture_output=True, text=True, timeout=880, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "result: ok" in proc.stdout
    # the upload path is said: SFTP through a local sshd where OpenSSH is installed (CI), else the folder
    if shutil.which("sshd") or Path("/usr/sbin/sshd").exists():
        assert "upload: SFTP through a local OpenSSH sshd" in proc.stdout
    else:
        assert "upload: folder transport" in proc.stdout

    # the last epoch's lobe points, measured by the server, against the twin's true displacement
    last = proc.stdout.split("epoch 4 at ")[1]
    rows = [m.groups() for line in last.splitlines() if (m := POINT_LINE.match(line))]
    assert len(rows) >= 3, last
    for point, measured, true, error in rows:
        assert float(true) > 0.3, (point, true)  # the lobe has moved by then
        # quarter-scale pictures: ~1-3 cm at 0.2-0.6 m, 7 cm at 1.5 m (bench/reports/change_demo_points.md)
        assert abs(float(error)) < 0.03 + 0.05 * float(true), (point, measured, true)

    mails = sorted((out / "mail").glob("*.eml"))
    assert mails, "no alert mail reached the sink"
    msg = email.message_from_bytes(mails[0].read_bytes(), policy=policy.default)
    assert "alert" in str(msg["Subject"]).lower()
    body = msg.get_body(preferencelist=("plain",))
    assert body is not None and "displacement +" in body.get_content()
    attachments = [part.get_filename() for part in msg.iter_attachments()]
    assert "displacement.png" in attachments
    assert any((out / "server" / "products").glob("epoch-*/change/*.tif"))

    # the web page: its URL, the viewer token and the command that serves the data again are printed, and
    # the map of the newest epoch is drawn from the real products (layers in the slope frame, arrows, points)
    assert re.search(r"^web page:  http://127\.0\.0\.1:\d+/", proc.stdout, re.M)
    assert re.search(r"^token:     swr_\S+   \(viewer\)", proc.stdout, re.M)
    assert f"slopewatch server serve --config {out / 'server' / 'server.toml'}" in proc.stdout
    from sqlalchemy import select

    from server.context import ServerContext
    from server.db.models import Epoch
    from server.web.mapview import OverlayCache, map_doc

    ctx = ServerContext.open(out / "server" / "server.toml", read_only_engine=True)
    with ctx.sessions() as session:
        newest = session.scalars(select(Epoch).where(Epoch.state == "done").order_by(Epoch.t_utc.desc())).first()
        assert newest is not None
        doc = map_doc(ctx, session, newest, OverlayCache())
    ctx.close()
    assert {"background", "difference", "displacement", "mask"} <= {layer["name"] for layer in doc.layers}
    assert doc.vectors and doc.points and doc.figures["stable_rms_m"] is not None
