"""The `slopewatch` dispatcher: every group ends quietly when its reader stops early."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_output_into_head_ends_without_a_traceback() -> None:
    # the usage printed 2000 times: more than a pipe buffer, so the writer meets the closed pipe
    done = subprocess.run(f"{sys.executable} -c 'import sys; from shared.cli import main; "
                          f"import builtins; p = builtins.print; builtins.print = lambda *a, **k: [p(*a, **k) "
                          f"for _ in range(2000)]; sys.exit(main(sys.argv[1:]))' --help | head -n 1",
                          shell=True, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0 and len(done.stdout.splitlines()) == 1
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr, done.stderr
