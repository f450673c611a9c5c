"""The stage registry: a stage is a callable taking an EpochContext and returning a StageResult.

Stages are named in server.toml `[processing] stages = [...]` either by a registered name or as
`package.module:function` / `/path/to/file.py:function`, so that worker processes can find them.
Stages that do photogrammetry are thin adapters: they read the files named in the context, call the pure
functions of server.pipeline and write their products (temp + rename) into context.product_dir.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from shared.config.server import ServerConfig
from shared.config.site import SiteConfig
from shared.errors import SlopewatchError


@dataclass(frozen=True)
class CaptureInfo:
    """One archived picture of the epoch."""

    capture_id: str
    station_id: str
    camera_key: str
    path: Path
    captured_at_utc: datetime
    width_px: int
    height_px: int
    sidecar: dict[str, Any]


@dataclass(frozen=True)
class ReferenceInfo:
    """The promoted reference epoch: its pictures, product folder and stage QC."""

    epoch_id: int
    captures: dict[str, CaptureInfo]
    product_dir: Path
    results: dict[str, dict[str, Any]]


@dataclass(frozen=True)
class EpochContext:
    """What a stage may read: the epoch's pictures, the site, earlier stages' QC, the reference."""

    epoch_id: int
    t_utc: datetime
    complete: bool
    captures: dict[str, CaptureInfo]
    site: SiteConfig
    config: ServerConfig
    product_dir: Path
    results: dict[str, dict[str, Any]]
    reference: ReferenceInfo | None
    attempt: int


@dataclass(frozen=True)
class ProductOut:
    """A file a stage wrote under product_dir."""

    name: str
    path: Path
    kind: str
    stats: dict[str, Any] | None = None


@dataclass(frozen=True)
class StabilisationOut:
    """The rotation found for one camera."""

    camera_key: str
    omega_deg: float
    phi_deg: float
    kappa_deg: float
    inliers: int
    residual_rms_px: float


@dataclass(frozen=True)
class SeriesOut:
    """Displacement of one virtual point at this epoch, metres (velocity/acceleration derived by the server)."""

    point_id: str
    displacement_m: float
    zone: str | None = None
    dx_m: float | None = None
    dy_m: float | None = None
    dz_m: float | None = None


@dataclass(frozen=True)
class StageResult:
    """A stage's QC numbers (JSON-ready, readable by later stages) and what it produced."""

    qc: dict[str, Any] = field(default_factory=dict)
    products: list[ProductOut] = field(default_factory=list)
    stabilisations: list[StabilisationOut] = field(default_factory=list)
    series: list[SeriesOut] = field(default_factory=list)


class EpochRejected(SlopewatchError):
    """A stage refuses the epoch for a reason in the data (fog, night, too few inliers): no retry."""


StageFn = Callable[[EpochContext], StageResult]

_REGISTRY: dict[str, StageFn] = {}


def register_stage(name: str, fn: StageFn, *, replace: bool = False) -> None:
    """Make a stage available under a name (call at import time of a plugin module)."""
    if name in _REGISTRY and _REGISTRY[name] is not fn and not replace:
        raise SlopewatchError(f"stage {name!r} is already registered")
    _REGISTRY[name] = fn


def registered_stages() -> list[str]:
    """Names of the registered stages."""
    _load_builtin()
    return sorted(_REGISTRY)


def resolve_stage(spec: str) -> StageFn:
    """Find a stage by registered name, 'module:function' or '/file.py:function'."""
    _load_builtin()
    if spec in _REGISTRY:
        return _REGISTRY[spec]
    if ":" not in spec:
        raise SlopewatchError(f"unknown stage {spec!r}; registered: {sorted(_REGISTRY)}")
    where, _, attr = spec.rpartition(":")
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
    _REGISTRY[spec] = fn
    return fn  # type: ignore[no-any-return]


def load_plugins(modules: list[str]) -> None:
    """Import the plugin modules named in the config (they call register_stage)."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise SlopewatchError(f"processing plugin module {name!r} cannot be imported: {exc}") from None


def _load_builtin() -> None:
    if "verify" not in _REGISTRY:
        from server.processing import builtin  # noqa: F401 - registers the built-in stages
