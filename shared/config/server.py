"""server.toml: the control-centre server (skeleton; the server extends it)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.config.loader import ConfigModel


class ServerConfig(ConfigModel):
    """The whole server.toml."""

    data_dir: str = Field(default="/var/lib/slopewatch", description="archive, products and inboxes live here")
    database_url: str = Field(default="sqlite:////var/lib/slopewatch/slopewatch.db")
    site_file: str = Field(default="/etc/slopewatch/site.toml")
    listen_host: str = "127.0.0.1"
    listen_port: int = Field(default=8080, gt=0, lt=65536)
    log_level: Literal["debug", "info", "warning", "error"] = "info"
