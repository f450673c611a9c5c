"""`slopewatch pipeline epoch`: one epoch end to end on files, as the server's queue runs it.

Stabilises the pair against the reference folder's pictures, builds its surface on the reference's grid and
compares it with the reference (server.epoch.run.process_epoch: the very functions the queue's stages call),
writing an epoch folder (server/epoch/folder.py) that can itself be the reference of a later epoch. Without
--reference-dir the pair is built as the first, reference epoch (its surface only).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from server.commands.pipeline._exits import EXIT_OK, call_service
from server.commands.pipeline.surface import formats_arg
from server.epoch.change import ChangeOptions
from server.epoch.folder import EpochPictures, read_reference_folder
from server.epoch.results import EpochResult
from server.epoch.run import capture_time, process_epoch
from server.epoch.surface import SurfaceOptions
from server.epoch.surface_folder import DEFAULT_CLOUD_FORMATS
from shared.clitools import print_json
from shared.config.loader import load_config
from shared.config.site import SiteConfig
from shared.errors import SlopewatchError

NAME = "epoch"
HELP = "stabilise, surface and change for one stereo pair against a reference epoch folder (as the server does)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--site", type=Path, required=True, help="the installation's site.toml")
    parser.add_argument("--reference-dir", type=Path, default=None,
                        help="the reference epoch folder (an earlier `pipeline epoch` --out, or a server "
                             "products/epoch-NNNNNN folder); omit to build the first, reference epoch")
    parser.add_argument("--left", type=Path, required=True, help="left picture (its IMG.jpg.json sidecar dates it)")
    parser.add_argument("--right", type=Path, required=True, help="right picture")
    parser.add_argument("--out", type=Path, required=True,
                        help="epoch folder to write (must not exist or be empty: refused before computing)")
    parser.add_argument("--left-camera", default="left", help="key of the left camera in site.toml")
    parser.add_argument("--right-camera", default="right", help="key of the right camera in site.toml")
    parser.add_argument("--grid-step-px", type=int, default=1,
                        help="a point at every N-th rectified pixel (the server's processing.point_spacing_px)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the stabilisation's robust estimator")
    parser.add_argument("--formats", type=formats_arg, default=DEFAULT_CLOUD_FORMATS, metavar="LIST",
                        help="point cloud files, comma-separated from ply, las, txt (default ply,las)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary")


def summary(result: EpochResult) -> dict[str, Any]:
    """What the epoch measured, JSON-ready."""
    out: dict[str, Any] = {"folder": str(result.folder),
                           "time_utc": None if result.time_utc is None else result.time_utc.isoformat(),
                           "reference": result.change is None,
                           "surface": {"points": result.surface.points, "coverage": result.surface.coverage}}
    if result.stabilise is not None:
        out["stabilise"] = {k: {"omega_deg": c.omega_deg, "phi_deg": c.phi_deg, "kappa_deg": c.kappa_deg,
                                "inliers": c.inliers, "residual_rms_px": c.residual_rms_px}
                            for k, c in sorted(result.stabilise.cameras.items())}
    if result.change is not None:
        out["change"] = {"qc": result.change.qc, "virtual_points": [p.row() for p in result.change.points]}
    return out


def run(args: argparse.Namespace) -> int:
    """Read the site and the reference folder, process the epoch, print what it measured."""
    site = load_config(args.site, SiteConfig)
    for option, path in (("--left", args.left), ("--right", args.right)):
        if not path.is_file():
            raise SlopewatchError(f"{option} {path}: file does not exist")
    reference = None if args.reference_dir is None else read_reference_folder(args.reference_dir, site)
    when, source = capture_time(args.left)
    pictures = EpochPictures({args.left_camera: args.left, args.right_camera: args.right}, when)
    options = SurfaceOptions(left_camera=args.left_camera, right_camera=args.right_camera,
                             grid_step_px=args.grid_step_px, cloud_formats=args.formats)
    result = call_service(NAME, lambda: process_epoch(site, pictures, args.out, reference, surface_options=options,
                                                      change_options=ChangeOptions(), seed=args.seed,
                                                      time_source=source))
    if isinstance(result, int):
        return result
    doc = summary(result)
    if args.json:
        print_json(doc)
    else:
        what = "reference epoch (surface only)" if result.change is None else "epoch compared with the reference"
        print(f"wrote {args.out}: {what}, {result.surface.points} points")
        for row in doc.get("change", {}).get("virtual_points", []):
            mag = row["magnitude_m"]
            print(f"  {row['point']}: {'-' if mag is None else f'{mag:.3f} m'}")
    return EXIT_OK
