"""Helpers shared by the station commands."""

from __future__ import annotations

import argparse
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.config import ConfigError, load_config, parse_config
from shared.config.station import DEFAULT_STATION_CONFIG, SpoolSection, StationConfig
from shared.errors import SlopewatchError
from station.control import Paths, daemon_pid, read_status

DEFAULT_STATE_DIR = str(StationConfig.model_fields["state_dir"].default)
DEFAULT_SPOOL_DIR = str(StationConfig.model_fields["spool_dir"].default)


def add_config(parser: argparse.ArgumentParser, nested: bool = False) -> None:
    """The --config option every station command takes (nested: on a sub-action, accepted there too)."""
    parser.add_argument("--config", default=argparse.SUPPRESS if nested else DEFAULT_STATION_CONFIG,
                        metavar="PATH",
                        help=f"station.toml (default {DEFAULT_STATION_CONFIG})")


def load(args: argparse.Namespace) -> tuple[StationConfig, Paths]:
    """Load the configuration and the daemon's state paths."""
    cfg = load_config(args.config, StationConfig)
    return cfg, Paths(cfg.state_dir)


@dataclass
class ReadOnlyView:
    """What a read-only command needs, found even when station.toml on disk is invalid."""

    cfg: StationConfig | None  # the file on disk, None when invalid
    config_error: str | None  # why the file on disk is invalid
    paths: Paths
    spool_dir: str
    spool: SpoolSection
    status: dict[str, Any] | None  # the daemon's last status.json
    pid: int | None  # the live daemon, or None
    cron: str | None  # the schedule in force (the file's, else the daemon's)

    @property
    def running_config(self) -> dict[str, Any] | None:
        """The configuration the daemon loaded (from status.json), or None."""
        conf = (self.status or {}).get("config")
        return conf if isinstance(conf, dict) else None

    def warning(self) -> str | None:
        """One line for stderr when the file on disk is invalid: what the daemon runs instead."""
        if self.config_error is None:
            return None
        running = self.running_config
        if self.pid is not None and running:
            what = (f"the daemon (pid {self.pid}) runs the configuration it loaded at "
                    f"{running.get('loaded_at_utc')} (sha256 {str(running.get('file_sha256'))[:12]})")
        elif self.pid is not None:
            what = f"the daemon (pid {self.pid}) runs the configuration it loaded before the file broke"
        else:
            what = "no daemon is running, and it will not start until the file is fixed"
        return (f"warning: {self.config_error.splitlines()[0].rstrip(':')} "
                f"({'; '.join(line.strip() for line in self.config_error.splitlines()[1:])}); {what}; "
                f"shown from {self.paths.root}; fix with `slopewatch station config validate`")


def _status(paths: Paths, needed: bool) -> dict[str, Any] | None:
    """status.json; when not needed (logs, queue list) an unreadable one counts as missing."""
    if needed:
        return read_status(paths)
    try:
        return read_status(paths)
    except SlopewatchError:
        return None


def load_read_only(args: argparse.Namespace, need_status: bool = True) -> ReadOnlyView:
    """Find the state and spool folders for status/queue/logs, falling back when station.toml is invalid.

    Order: the valid file; else its raw `state_dir`/`spool_dir` when those still read as text; else the
    defaults; the spool folder and limits the daemon runs with (status.json `config`) win over the raw file.
    """
    try:
        cfg = load_config(args.config, StationConfig)
    except ConfigError as exc:
        raw = _raw_toml(Path(args.config))
        state_dir = raw.get("state_dir") if isinstance(raw.get("state_dir"), str) else DEFAULT_STATE_DIR
        paths = Paths(str(state_dir))
        status = _status(paths, need_status)
        pid = daemon_pid(paths)
        if status is None and pid is None:
            raise  # nothing to show from the state folder either: the file's own error is the answer
        running = (status or {}).get("config")
        running_cfg = running.get("running") if isinstance(running, dict) else None
        spool_dir = raw.get("spool_dir") if isinstance(raw.get("spool_dir"), str) else DEFAULT_SPOOL_DIR
        spool = SpoolSection()
        cron: str | None = None
        if isinstance(running_cfg, dict):
            try:
                daemon_cfg = parse_config(running_cfg, StationConfig, "status.json config")
            except ConfigError:
                daemon_cfg = None
            if daemon_cfg is not None:
                spool_dir, spool, cron = daemon_cfg.spool_dir, daemon_cfg.spool, daemon_cfg.schedule.capture_cron
        return ReadOnlyView(None, str(exc), paths, str(spool_dir), spool, status, pid, cron)
    paths = Paths(cfg.state_dir)
    return ReadOnlyView(cfg, None, paths, cfg.spool_dir, cfg.spool, _status(paths, need_status),
                        daemon_pid(paths), cfg.schedule.capture_cron)


def _raw_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}


def warn(view: ReadOnlyView) -> None:
    """Print the invalid-file warning on stderr (read-only commands go on)."""
    text = view.warning()
    if text:
        print(text, file=sys.stderr)
