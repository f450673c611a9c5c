"""Checks of server.toml against the site.toml it names: every name one file uses must exist in the other."""

from __future__ import annotations

from shared.config.loader import ConfigError
from shared.config.server import ServerConfig
from shared.config.site import SiteConfig


def context_problems(config: ServerConfig, site: SiteConfig, site_file: str) -> list[str]:
    """One line per name in server.toml that site.toml lacks (key, value, what site.toml has)."""
    problems: list[str] = []
    cameras = sorted(site.cameras)
    for key in ("left_camera", "right_camera"):
        value = getattr(config.pairing, key)
        if value not in site.cameras:
            problems.append(f"key 'pairing.{key}': bad value {value!r}: expected a camera of {site_file} "
                            f"(it has {cameras})")
    if config.pairing.left_camera == config.pairing.right_camera:
        problems.append(f"key 'pairing.right_camera': bad value {config.pairing.right_camera!r}: expected "
                        "another camera than pairing.left_camera")
    points = sorted(p.id for p in site.virtual_points)
    zones = sorted({p.zone for p in site.virtual_points if p.zone is not None})
    for i, rule in enumerate(config.alerts.rules):
        if rule.point is not None and rule.point not in points:
            problems.append(f"key 'alerts.rules.{i}.point' (rule '{rule.name}'): bad value {rule.point!r}: "
                            f"expected a virtual point of {site_file} (it has {points})")
        if rule.zone is not None and rule.zone not in zones:
            problems.append(f"key 'alerts.rules.{i}.zone' (rule '{rule.name}'): bad value {rule.zone!r}: "
                            f"expected a zone of {site_file}'s virtual points (it has {zones})")
    return problems


def check_context(config: ServerConfig, site: SiteConfig, config_file: str, site_file: str) -> None:
    """Raise ConfigError naming server.toml when it names cameras, points or zones that site.toml lacks."""
    problems = context_problems(config, site, site_file)
    if problems:
        raise ConfigError(config_file, problems)
