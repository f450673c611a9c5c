"""Triangulated surface model as a PLY mesh (seed 002 sect. 4 step 8: the model an operator checks)."""

from __future__ import annotations

from pathlib import Path

from server.pipeline.surface import SurfaceGrid, mesh_from_grid
from server.products.ply import write_mesh_ply


def write_surface_mesh(path: str | Path, surface: SurfaceGrid, comments: list[str] | None = None,
                       max_step_cells: float = 3.0) -> tuple[int, int]:
    """Mesh the grid's filled cells in world coordinates and write it; returns (vertices, faces)."""
    vertices, rgb, faces = mesh_from_grid(surface, max_step_cells)
    write_mesh_ply(path, vertices, rgb, faces, comments)
    return len(vertices), len(faces)
