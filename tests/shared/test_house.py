"""House boundaries: what each side may import, and the command's groups."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from shared import cli

ROOT = Path(__file__).resolve().parents[2]

IMPORT_ALL = """
import importlib, pkgutil, sys
pkg = importlib.import_module({package!r})
skip = {skip!r}
for info in pkgutil.walk_packages(pkg.__path__, prefix={package!r} + "."):
    if not any(info.name == s or info.name.startswith(s + ".") for s in skip):
        importlib.import_module(info.name)
bad = sorted(m for m in {forbidden!r} if m in sys.modules)
print(",".join(bad))
"""


def imported_forbidden(package: str, forbidden: list[str], skip: list[str]) -> str:
    code = IMPORT_ALL.format(package=package, forbidden=forbidden, skip=skip)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_station_imports_no_numpy_opencv_scipy_or_server() -> None:
    assert imported_forbidden("station", ["server", "cv2", "scipy", "numpy"], skip=[]) == ""


def test_server_never_imports_station() -> None:
    assert imported_forbidden("server", ["station"], skip=[]) == ""


def test_shared_imports_neither_side() -> None:
    assert imported_forbidden("shared", ["station", "server"], skip=[]) == ""


def test_shared_core_needs_no_numpy() -> None:
    light = ["shared.wire", "shared.config", "shared.log", "shared.fsutil", "shared.cli", "shared.clitools"]
    code = "import sys\n" + "".join(f"import {m}\n" for m in light) + "print('numpy' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert done.stdout.strip() == "False", done.stderr


def _top_level_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize(("side", "never"), [("station", "server"), ("server", "station"),
                                             ("shared", "station"), ("shared", "server")])
def test_no_source_file_crosses_the_boundary(side: str, never: str) -> None:
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / side).rglob("*.py") if never in _top_level_imports(p)]
    assert offenders == []


@pytest.mark.parametrize("group", [*cli.GROUPS])
def test_every_group_has_help(group: str) -> None:
    done = subprocess.run([sys.executable, "-m", "shared.cli", group, "--help"], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"usage: slopewatch {group}")


def test_top_level_help_lists_groups_without_importing_them() -> None:
    code = ("import sys; from shared.cli import main; main(['--help']);"
            "print([m for m in ('station', 'server', 'numpy') if m in sys.modules])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert all(name in done.stdout for name in cli.GROUPS)
    assert done.stdout.strip().endswith("[]")


def test_unknown_group_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["stations"]) == 2
    assert "unknown group 'stations'" in capsys.readouterr().err


def test_missing_extra_gives_one_clear_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "needs_gphoto2.py").write_text("import gphoto2\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(sys.modules, "gphoto2", None)
    monkeypatch.setitem(cli.GROUPS, "station", cli.Group("needs_gphoto2", "station", "test"))
    assert cli.main(["station", "status"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "'gphoto2' is not installed" in err
    assert "pip install 'slopewatch[station]'" in err


def _server_imports(path: Path) -> set[str]:
    """Every server.* module a file imports, at the top or inside a function."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names if alias.name.startswith("server.")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.startswith("server."):
            names.add(node.module)
    return names


def test_pipeline_stages_import_no_service_code() -> None:
    """server/pipeline/ holds pure stages: it imports only itself from server (no files, DB, queue or CLI)."""
    offenders = {str(p.relative_to(ROOT)): sorted(m for m in _server_imports(p) if not m.startswith("server.pipeline"))
                 for p in (ROOT / "server" / "pipeline").rglob("*.py")}
    assert {k: v for k, v in offenders.items() if v} == {}
