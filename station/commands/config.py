"""`slopewatch station config show|validate|set KEY VALUE`: read, check and change station.toml."""

from __future__ import annotations

import argparse
import grp
import os
import re
import signal
import stat
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

from shared.clitools import print_json
from shared.config import ConfigError, parse_config
from shared.config.station import StationConfig
from shared.errors import SlopewatchError
from shared.fsutil import atomic_writer
from station.commands._common import add_config
from station.config_files import missing_files
from station.control import Paths, access_needed, daemon_pid, signal_daemon, submit_request

NAME = "config"
HELP = "show, validate or change station.toml (set validates, writes atomically, reloads the daemon)"
DESCRIPTION = """\
show: the configuration with every default filled in (JSON). validate: check the file and that the
key files and serial ports it names exist; exit 1 naming each bad key. set: change one key; the
whole file is validated first, written atomically keeping its owner and comments, and the running
daemon reloads it (state_dir and spool_dir only with the daemon stopped).

examples:
  slopewatch station config show
  slopewatch station config validate
  sudo slopewatch station config set schedule.capture_cron "0 7-17 * * *"
  sudo slopewatch station config set rules.min_battery_v 11.8
  sudo slopewatch station config set upload.windows_utc '["06:00-07:00", "18:00-19:00"]'
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    show = "print the validated configuration with defaults (JSON)"
    add_config(actions.add_parser("show", help=show, description=show), nested=True)
    text = ("check the file, and that the key files and serial ports it names exist; exit 1 naming the "
            "bad key")
    validate = actions.add_parser("validate", help=text, description=text)
    add_config(validate, nested=True)
    validate.add_argument("--syntax-only", action="store_true",
                          help="check the file only, not the files it names (the unit's start check: a sensor "
                               "board still enumerating must not keep the daemon from capturing)")
    setter = actions.add_parser("set", help="change one key (validated, atomic, daemon reloads)")
    add_config(setter, nested=True)
    setter.add_argument("key", help="dotted key, e.g. schedule.capture_cron")
    setter.add_argument("value", help="TOML value (12, true, [1, 2], \"text\"); bare words are text")


def _read(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(str(path), [f"cannot read the file: {exc.strerror}"]) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), [f"not valid TOML: {exc}"]) from None


def parse_value(text: str) -> Any:
    """A TOML value from the command line; anything that is not valid TOML is taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def set_key(data: dict[str, Any], key: str, value: Any) -> None:
    """Set a dotted key in nested tables, creating tables as needed."""
    parts = key.split(".")
    if not all(parts):
        raise SlopewatchError(f"bad key {key!r}")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise SlopewatchError(f"key {key!r}: '{part}' is not a table")
        node = child
    node[parts[-1]] = value


def run(args: argparse.Namespace) -> int:
    """Do the action."""
    path = Path(args.config)
    data = _read(path)
    cfg = parse_config(data, StationConfig, str(path))
    check_cron(cfg, str(path))
    if args.action == "show":
        print_json(cfg.model_dump(mode="json"))
        return 0
    if args.action == "validate":
        problems = [] if args.syntax_only else missing_files(cfg)
        if problems:
            raise ConfigError(str(path), problems)
        print_json({"valid": True, "path": str(path), "station_id": cfg.station_id,
                    "files_checked": not args.syntax_only})
        return 0
    set_key(data, args.key, parse_value(args.value))
    new = parse_config(data, StationConfig, f"{path} (after setting {args.key})")
    check_cron(new, f"{path} (after setting {args.key})")
    running = Paths(cfg.state_dir)  # the running daemon lives where the file pointed before this change
    pid = daemon_pid(running)
    for key in RESTART_KEYS:
        if pid is not None and getattr(new, key) != getattr(cfg, key):
            raise SlopewatchError(
                f"{path}: key '{key}': the running daemon (pid {pid}) uses {getattr(cfg, key)!r} and would be "
                f"lost to `station status` and `capture-now`; stop it first (sudo systemctl stop "
                f"slopewatch-station), set the key, move the folder's contents if needed, then start it")
    text = path.read_text(encoding="utf-8")
    edited = edit_in_place(text, args.key, data_value(data, args.key))
    write_keeping_owner(path, edited if _parses_to(edited, data) else tomli_w.dumps(data))
    reloaded = pid is not None and signal_daemon(running, signal.SIGHUP)
    if pid is not None and not reloaded:  # another user's daemon: it reads requests on its own
        submit_request(running, "reload", command="config set")
        reloaded = True
    out = {"set": args.key, "value": data_value(data, args.key), "path": str(path), "daemon_reloaded": reloaded}
    if args.key.split(".")[0] == "station_id" and pid is not None:
        out["note"] = "station_id takes effect when the daemon restarts (sudo systemctl restart slopewatch-station)"
    print_json(out)
    return 0


RESTART_KEYS = ("state_dir", "spool_dir")


def check_cron(cfg: StationConfig, source: str) -> None:
    """Refuse a crontab expression APScheduler cannot read."""
    from station.daemon import cron_trigger

    try:
        cron_trigger(cfg.schedule.capture_cron)
    except ValueError as exc:
        raise ConfigError(source, [f"key 'schedule.capture_cron': bad value {cfg.schedule.capture_cron!r}: "
                                   f"expected a 5-field crontab (minute hour day month weekday): {exc}"]) from None


def data_value(data: dict[str, Any], key: str) -> Any:
    """Look a dotted key up."""
    node: Any = data
    for part in key.split("."):
        node = node[part]
    return node


def edit_in_place(text: str, key: str, value: Any) -> str:
    """The file with KEY's `name = value` line changed, or added under its table, comments and layout kept.

    A plain line edit: the caller checks that the result parses to the intended data, else rewrites the file.
    """
    *tables, name = key.split(".")
    table, current = ".".join(tables), ""
    literal = toml_literal(value)
    lines = [line if line.endswith("\n") else line + "\n" for line in text.splitlines()]
    insert_at: int | None = None
    for i, line in enumerate(lines):
        header = re.match(r"^\s*(\[+)\s*([^\[\]#]*?)\s*\]+\s*(#.*)?$", line)
        if header:  # [[array]] tables never match a dotted key
            if not table and insert_at is None:
                insert_at = i  # a top-level key goes before the first table
            current = ("[[" if len(header.group(1)) > 1 else "") + re.sub(r"\s*\.\s*", ".", header.group(2))
            if current == table:
                insert_at = i + 1
            continue
        match = re.match(rf"^(\s*{re.escape(name)}\s*=\s*)(.*?)(\s+#.*)?$", line.rstrip("\r\n"))
        if match and current == table:
            lines[i] = match.group(1) + literal + (match.group(3) or "") + "\n"
            return "".join(lines)
    if insert_at is None:
        lines += ["\n", f"[{table}]\n"] if table else []
        insert_at = len(lines)
    lines.insert(insert_at, f"{name} = {literal}\n")
    return "".join(lines)


def toml_literal(value: Any) -> str:
    """A value as TOML text on one line where it can be (arrays of plain values stay inline)."""
    if isinstance(value, list) and not any(isinstance(item, dict | list) for item in value):
        return "[" + ", ".join(toml_literal(item) for item in value) + "]"
    return tomli_w.dumps({"v": value})[len("v = "):].rstrip("\n")


def _parses_to(text: str, data: dict[str, Any]) -> bool:
    try:
        return tomllib.loads(text) == data
    except tomllib.TOMLDecodeError:
        return False


def write_keeping_owner(path: Path, text: str) -> None:
    """Atomic replace that keeps the file's mode, owner and group (station.toml is 0640 root:slopewatch).

    A caller who may not write the folder, or could not give the new file the old owner, gets a
    SlopewatchError saying what is needed, and the file stays as it was.
    """
    before = path.stat()
    try:
        with atomic_writer(path) as handle:
            handle.write(text.encode("utf-8"))
            try:
                os.fchown(handle.fileno(), before.st_uid, before.st_gid)
            except PermissionError:  # the new file would belong to the caller: refuse, the temp is removed
                raise SlopewatchError(
                    f"{path} belongs to {_owner(before)}; writing it as {_owner(None)} would change its owner; "
                    f"{access_needed(path, 'config set ...')}") from None
            os.fchmod(handle.fileno(), stat.S_IMODE(before.st_mode))
    except PermissionError:
        raise SlopewatchError(f"no permission to write {path} (or a temp file beside it in {path.parent}); "
                              f"{access_needed(path, 'config set ...')}") from None


def _owner(st: os.stat_result | None) -> str:
    """'user:group' of a stat result, or of this process when None."""
    import pwd

    uid, gid = (st.st_uid, st.st_gid) if st is not None else (os.geteuid(), os.getegid())
    try:
        user = pwd.getpwuid(uid).pw_name
    except KeyError:
        user = str(uid)
    try:
        group = grp.getgrgid(gid).gr_name
    except KeyError:
        group = str(gid)
    return f"{user}:{group}"
