"""Run xdem 0.2.3 NuthKaab on DEM pairs; executed by bench/coreg_nuthkaab.py inside xdem's own venv.

Usage: python coreg_xdem_runner.py JOBS.json  ->  prints one JSON list on stdout.
JOBS.json: [{"name": ..., "reference": path, "dem": path, "repeats": n}]
"""

from __future__ import annotations

import json
import statistics
import sys
import time
import warnings

warnings.filterwarnings("ignore")

import xdem  # noqa: E402  (after the warning filter: xdem warns on import)


def main() -> int:
    """Fit each pair `repeats` times; report the shift and the median fit time."""
    with open(sys.argv[1]) as handle:
        jobs = json.load(handle)
    results = []
    for job in jobs:
        ref = xdem.DEM(job["reference"])
        tba = xdem.DEM(job["dem"])
        times, shift = [], None
        for _ in range(int(job["repeats"])):
            nk = xdem.coreg.NuthKaab()
            t0 = time.perf_counter()
            nk.fit(ref, tba)
            times.append(time.perf_counter() - t0)
            aff = nk.meta["outputs"]["affine"]
            shift = {"x": float(aff["shift_x"]), "y": float(aff["shift_y"]), "z": float(aff["shift_z"])}
        t0 = time.perf_counter()
        aligned = nk.apply(tba)
        apply_s = time.perf_counter() - t0
        dh_after = (ref - aligned.reproject(ref, silent=True)).data.compressed()
        results.append({"name": job["name"], "shift_m": shift, "fit_s": times,
                        "fit_s_median": statistics.median(times), "apply_s": apply_s,
                        "after_nmad": float(xdem.spatialstats.nmad(dh_after)),
                        "xdem_version": xdem.__version__})
    json.dump(results, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
