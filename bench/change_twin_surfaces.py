"""Surface folders with exact truth from the digital twin, for the change stage when stereo surfaces are absent.

For a window of the slope frame, each epoch's surface model is the twin's moved ground seen on a fixed
(u, v) grid: the material point m with m + D(m) = q (fixed-point iteration) gives height h0(m) + Dw(m) at
cell q, and the orthoimage is a band-limited texture attached to m (so it moves with the ground exactly).
Noise, a vertical offset and a horizontal misalignment per epoch can be added (what co-registration must
remove). Written in the layout of `slopewatch pipeline surface` (surface.json, surface_slope.tif,
ortho_slope.tif); truth/NNN.npz holds the displacement since epoch 0 at each cell's reference position.

Used by tests/pipeline/test_change_cmd.py and bench/change_twin.py.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.products.geotiff import write_geotiff
from shared.twin.api import site_toml_text
from shared.twin.config import scenario_config
from shared.twin.fields import GridField, band_noise
from shared.twin.products import site_config
from shared.twin.scene import scene_for


@dataclass(frozen=True)
class Window:
    """Slope-frame window and cell of the generated grids."""

    u0_m: float = 45.0
    v0_m: float = -15.0
    width_m: float = 50.0
    height_m: float = 50.0
    cell_m: float = 0.25


def make_twin_surfaces(root: Path, scenario: str = "saxe", seed: int = 0, epochs: int = 3,
                       window: Window | None = None, height_noise_m: float = 0.005, image_noise: float = 0.02,
                       offsets_m: dict[int, tuple[float, float, float]] | None = None) -> dict[str, object]:
    """Write root/site.toml, root/epochs/NNN/ (surface folders) and root/truth/NNN.npz."""
    w = window or Window()
    cfg = scenario_config(scenario, seed=seed, epochs=epochs, scale=0.25)
    scene = scene_for(cfg)
    site = site_config(scene)
    root.mkdir(parents=True, exist_ok=True)
    (root / "site.toml").write_text(site_toml_text(scene))
    nu, nv = round(w.width_m / w.cell_m), round(w.height_m / w.cell_m)
    uu, vv = np.meshgrid(w.u0_m + w.cell_m * (np.arange(nu) + 0.5), w.v0_m + w.cell_m * (np.arange(nv) + 0.5))
    uu32, vv32 = uu.astype(np.float32), vv.astype(np.float32)
    margin = 3.0
    tex_cell = 0.05
    tex_shape = (round((w.height_m + 2 * margin) / tex_cell), round((w.width_m + 2 * margin) / tex_cell))
    rng = np.random.default_rng(seed + 1000)
    tex = GridField(w.u0_m - margin, w.v0_m - margin, tex_cell,
                    band_noise(rng, tex_shape, tex_cell, 4 * w.cell_m, 8.0, 0.8))
    frame_doc = {"origin_m": [float(x) for x in scene.frame.origin_m],
                 "axes": [[float(x) for x in row] for row in scene.frame.axes]}
    truth_paths = []
    for k in range(epochs):
        disp = scene.displacement(k)
        mu, mv = uu32.copy(), vv32.copy()
        dw = np.zeros_like(mu)
        if disp is not None:
            for _ in range(8):
                d = disp.sample(mu, mv)
                mu, mv = (uu32 - d[..., 0]).astype(np.float32), (vv32 - d[..., 1]).astype(np.float32)
            dw = disp.sample(mu, mv)[..., 2]
        ek = np.random.default_rng(seed * 100 + k)
        off = (offsets_m or {}).get(k, (0.0, 0.0, 0.0))
        # an epoch misaligned by (du, dv): its cell q shows the ground that belongs at q + (du, dv)
        su, sv = (mu + np.float32(off[0])).astype(np.float32), (mv + np.float32(off[1])).astype(np.float32)
        if disp is not None and (off[0] or off[1]):
            for _ in range(8):
                d = disp.sample(su, sv)
                su = (uu32 + np.float32(off[0]) - d[..., 0]).astype(np.float32)
                sv = (vv32 + np.float32(off[1]) - d[..., 1]).astype(np.float32)
            dw = disp.sample(su, sv)[..., 2]
        height = scene.height.sample(su, sv) + dw + off[2] + ek.normal(0, height_noise_m, uu.shape)
        grey = 0.5 + 0.18 * tex.sample(su, sv) + ek.normal(0, image_noise, uu.shape)
        rgb = np.clip(np.stack([grey] * 3) * 255, 0, 255).astype(np.uint8)
        folder = root / "epochs" / f"{k:03d}"
        folder.mkdir(parents=True, exist_ok=True)
        transform = (w.cell_m, 0.0, w.u0_m, 0.0, w.cell_m, w.v0_m)
        bands = np.stack([height, np.full(uu.shape, 4.0), np.full(uu.shape, height_noise_m),
                          np.full(uu.shape, height_noise_m)])
        write_geotiff(folder / "surface_slope.tif", bands, transform, None,
                      band_names=("height_m", "count", "spread_m", "precision_m"))
        write_geotiff(folder / "ortho_slope.tif", rgb, transform, None, nodata=None,
                      band_names=("red", "green", "blue"))
        meta = {"format": "slopewatch-surface", "format_version": 1, "site_id": site.site_id,
                "crs_epsg": site.crs_epsg, "slope_frame": frame_doc,
                "slope_grid": {"u0_m": w.u0_m, "v0_m": w.v0_m, "cell_m": w.cell_m, "rows": nv, "cols": nu,
                               "file": "surface_slope.tif"},
                "time_utc": scene.epoch(k).time_utc.strftime("%Y-%m-%dT%H:%M:%SZ"), "source": "twin truth"}
        (folder / "surface.json").write_text(json.dumps(meta, indent=2))
        tdir = root / "truth"
        tdir.mkdir(exist_ok=True)
        d_ref = disp.sample(uu32, vv32) if disp is not None else np.zeros((*uu.shape, 3), np.float32)
        np.savez(tdir / f"{k:03d}.npz", displacement_slope_m=d_ref, u_m=uu, v_m=vv)
        truth_paths.append(str(tdir / f"{k:03d}.npz"))
    return {"site": str(root / "site.toml"), "epochs": [str(root / "epochs" / f"{k:03d}") for k in range(epochs)],
            "truth": truth_paths, "frame": frame_doc, "site_id": site.site_id}
