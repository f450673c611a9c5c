"""The server's runtime context: configuration, site, folders and database, opened once per process."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from server.db.models import Camera, Station
from server.db.session import make_engine, make_sessionmaker, transaction
from shared.config import load_config
from shared.config.context import check_context
from shared.config.server import ServerConfig
from shared.config.site import CameraSection, SiteConfig
from shared.errors import SlopewatchError


@dataclass(frozen=True)
class Paths:
    """Where the server keeps things under its data dir."""

    data_dir: Path
    inbox: Path
    station_subdir: str = ""

    @property
    def archive(self) -> Path:
        """Content-addressed picture archive."""
        return self.data_dir / "archive"

    @property
    def quarantine(self) -> Path:
        """Refused inputs with their reasons."""
        return self.data_dir / "quarantine"

    @property
    def products(self) -> Path:
        """Per-epoch products."""
        return self.data_dir / "products"

    def station_inbox(self, station_id: str) -> Path:
        """The folder a station uploads into (inside its SFTP chroot when station_subdir is set)."""
        return self.inbox / station_id / self.station_subdir if self.station_subdir else self.inbox / station_id

    def resolve(self, relative: str) -> Path:
        """A path stored relative to the data dir, made absolute (refusing escapes)."""
        path = (self.data_dir / relative).resolve()
        if not path.is_relative_to(self.data_dir.resolve()):
            raise SlopewatchError(f"stored path {relative!r} leaves the data dir")
        return path

    def relative(self, path: Path) -> str:
        """A path under the data dir as stored in the database."""
        return path.resolve().relative_to(self.data_dir.resolve()).as_posix()


def now_utc() -> datetime:
    """The current time, aware UTC."""
    return datetime.now(UTC)


class ServerContext:
    """Everything a server process needs: config, site, paths and a session factory."""

    def __init__(self, config: ServerConfig, site: SiteConfig, config_path: Path | None = None,
                 *, read_only_engine: bool = False) -> None:
        self.config = config
        self.site = site
        self.config_path = config_path
        data_dir = Path(config.data_dir)
        inbox = Path(config.ingest.inbox_dir) if config.ingest.inbox_dir else data_dir / "inbox"
        self.paths = Paths(data_dir=data_dir, inbox=inbox, station_subdir=config.ingest.station_subdir)
        self.engine: Engine = make_engine(config.database_url, immediate=not read_only_engine,
                                          where=str(config_path or "server.toml"))
        self.sessions: sessionmaker[Session] = make_sessionmaker(self.engine)
        self.stations: dict[str, tuple[str, CameraSection]] = {
            cam.station_id: (key, cam) for key, cam in site.cameras.items()
        }

    @classmethod
    def open(cls, config_path: str | Path, *, read_only_engine: bool = False) -> ServerContext:
        """Load server.toml and the site file it names."""
        path = Path(config_path)
        config = load_config(path, ServerConfig)
        from server.processing.stages import check_stages  # the registry imports the stage contract only

        check_stages(config, str(path))
        site_path = Path(config.site_file)
        if not site_path.is_absolute():
            site_path = path.parent / site_path
        site = load_config(site_path, SiteConfig)
        check_context(config, site, str(path), str(site_path))
        return cls(config, site, path, read_only_engine=read_only_engine)

    def ensure_layout(self) -> None:
        """Create the folders and one inbox (with receipts/) per station of the site."""
        for folder in (self.paths.data_dir, self.paths.archive, self.paths.quarantine, self.paths.products):
            folder.mkdir(parents=True, exist_ok=True)
        for station_id in self.stations:
            (self.paths.station_inbox(station_id) / "receipts").mkdir(parents=True, exist_ok=True)

    def sync_stations(self) -> None:
        """Record the site's stations and cameras in the database (idempotent)."""
        with transaction(self.sessions) as session:
            for station_id, (key, cam) in self.stations.items():
                if session.get(Station, station_id) is None:
                    session.add(Station(id=station_id, camera_key=key, created_at=now_utc()))
                    session.flush()
                row = session.query(Camera).filter_by(station_id=station_id, camera_id=cam.camera_id).one_or_none()
                if row is None:
                    session.add(Camera(station_id=station_id, camera_id=cam.camera_id, camera_key=key,
                                       width_px=cam.width_px, height_px=cam.height_px))
                else:
                    row.camera_key, row.width_px, row.height_px = key, cam.width_px, cam.height_px

    def close(self) -> None:
        """Release database connections."""
        self.engine.dispose()
