"""The stage registry: a stage is a callable taking an EpochContext and returning a StageResult.

Stages are named in server.toml `[processing] stages = [...]` by a built-in name (BUILTIN_STAGES: the
measuring chain, imported only when a stage runs), a name a plugin module registers (`plugin_modules`), or
`package.module:function` / `/path/to/file.py:function`, so that worker processes can find them. Every
name is checked when the configuration is loaded (check_stages), not when a job runs.
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

from server.processing.stage_types import (
    CaptureInfo,
    EpochContext,
    EpochRejected,
    ProductOut,
    ReferenceInfo,
    SeriesOut,
    StabilisationOut,
    StageFn,
    StageResult,
)
from shared.config.server import DEFAULT_STAGES, ServerConfig
from shared.errors import SlopewatchError

# the stage contract, re-exported for plugins
__all__ = ["BUILTIN_STAGES", "CaptureInfo", "EpochContext", "EpochRejected", "ProductOut", "ReferenceInfo",
           "SeriesOut", "StabilisationOut", "StageFn", "StageResult", "check_stages", "load_plugins",
           "preload_stages", "register_stage", "registered_stages", "resolve_stage"]

# the built-in stages by name and where they live (imported on first use: no registration at import time)
BUILTIN_STAGES: dict[str, str] = {
    "verify": "server.processing.builtin:verify",
    "stabilise": "server.processing.photogrammetry:stabilise_stage",
    "surface": "server.processing.photogrammetry:surface_stage",
    "change": "server.processing.photogrammetry:change_stage",
}
assert tuple(BUILTIN_STAGES) == DEFAULT_STAGES

_REGISTRY: dict[str, StageFn] = {}


def register_stage(name: str, fn: StageFn, *, replace: bool = False) -> None:
    """Make a stage available under a name (call at import time of a plugin module)."""
    taken = name in BUILTIN_STAGES or (name in _REGISTRY and _REGISTRY[name] is not fn)
    if taken and not replace:
        raise SlopewatchError(f"stage {name!r} is already registered")
    _REGISTRY[name] = fn


def registered_stages() -> list[str]:
    """Names of the built-in and registered stages."""
    return sorted(set(BUILTIN_STAGES) | set(_REGISTRY))


def resolve_stage(spec: str) -> StageFn:
    """Find a stage by registered or built-in name, 'module:function' or '/file.py:function'."""
    if spec in _REGISTRY:
        return _REGISTRY[spec]
    if spec in BUILTIN_STAGES:
        fn = _load(BUILTIN_STAGES[spec], spec)
        _REGISTRY.setdefault(spec, fn)
        return _REGISTRY[spec]
    if ":" not in spec:
        raise SlopewatchError(f"unknown stage {spec!r}; known: {registered_stages()}")
    fn = _load(spec, spec)
    _REGISTRY[spec] = fn
    return fn


def _load(target: str, spec: str) -> StageFn:
    where, _, attr = target.rpartition(":")
    try:
        if where.endswith(".py"):
            module_name = "slopewatch_stage_" + Path(where).stem
            loader_spec = importlib.util.spec_from_file_location(module_name, where)
            if loader_spec is None or loader_spec.loader is None:
                raise ImportError(where)
            module = importlib.util.module_from_spec(loader_spec)
            loader_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
        fn = getattr(module, attr)
    except (ImportError, AttributeError, OSError) as exc:
        raise SlopewatchError(f"stage {spec!r} cannot be loaded: {exc}") from None
    if not callable(fn):
        raise SlopewatchError(f"stage {spec!r} is not callable")
    return fn  # type: ignore[no-any-return]


def load_plugins(modules: list[str]) -> None:
    """Import the plugin modules named in the config (they call register_stage)."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise SlopewatchError(f"processing plugin module {name!r} cannot be imported: {exc}") from None


def preload_stages(config: ServerConfig) -> None:
    """Import the configured stages' modules once, when a worker process starts, not inside its first epoch."""
    load_plugins(config.processing.plugin_modules)
    for spec in config.processing.stages:
        resolve_stage(spec)


def check_stages(config: ServerConfig, source: str) -> None:
    """Refuse a configuration naming a stage that is neither built-in, registered by a plugin nor loadable."""
    load_plugins(config.processing.plugin_modules)
    for i, spec in enumerate(config.processing.stages):
        if spec in BUILTIN_STAGES or spec in _REGISTRY:
            continue
        if ":" not in spec:
            raise SlopewatchError(f"{source}: processing.stages[{i}] = {spec!r}: unknown stage; known: "
                                  f"{registered_stages()} (or 'package.module:function')")
        try:
            resolve_stage(spec)
        except SlopewatchError as exc:
            raise SlopewatchError(f"{source}: processing.stages[{i}]: {exc}") from None
