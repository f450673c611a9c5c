"""TOML configuration: one loader, and one pydantic model per file kind."""

from shared.config.loader import ConfigError, load_config, parse_config

__all__ = ["ConfigError", "load_config", "parse_config"]
