"""Bench: velocity and its uncertainty on camera-like series (issue #29 part 5), today's chain against the new one.

Methods, all on the same series in one run:
  old_chain    what `pipeline change` ran before #29: robust 7-day moving average, then a 14-day weighted local
               quadratic on the averages (server/pipeline/series.py at commit 56d0204, loaded from git)
  old_server   what the server stored for the API and the alerts: backward difference of two epochs
  new          server.pipeline.series.kinematics_at, 30-day window (products, server, API, alerts)
  line30       a plain least-squares line over the same 30-day window (np.polyfit), OLS sigma

Series (seeded, synthetic: /work/shared/data holds no GNSS or prism series; grep of the SOURCE.txt files):
  camera       one epoch per 2 days for a year, fog gaps of 4-20 days and 10 % lost epochs, 2 cm noise, 5 %
               gross errors of 10-50 cm (seed 002 sect. 5 reports a 40 cm one), creep with a seasonal
               velocity and a snow-melt surge (0.5-4 mm/day background, surges to 6-20 mm/day)
  gnss_like    the issue's protocol: a daily GNSS-like series of the same motions (3 mm white + 1 mm/sqrt(day)
               random-walk noise), subsampled to one value per 2 days with 2 cm noise added; the reference is
               a plain 30-day line fit to the daily GNSS (as in the issue); no gross errors

References: `truth` is the motion's instantaneous velocity; `line_ref` a 30-day line fit of the noise-free
motion (camera) or of the daily GNSS (gnss_like) over the estimator's window (trailing in the causal scope).
Scopes: every epoch with the whole series known (products), and `causal`: each epoch estimated from the epochs
up to it (what the alert rules see).

Run: .venv/bin/python bench/series_kinematics.py [--series N]  -> bench/reports/series_kinematics.{json,md}
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from bench_common import machine

from server.pipeline.series import DEFAULT_WINDOW_DAYS, kinematics_at, window_of

ROOT = Path(__file__).resolve().parents[1]
REPORTS = ROOT / "bench" / "reports"
OLD_COMMIT = "56d0204"
Estimator = Callable[[np.ndarray, np.ndarray, int], tuple[float, float]]


def old_module() -> types.ModuleType:
    """server/pipeline/series.py as it was before issue #29 (the chain `pipeline change` ran)."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{OLD_COMMIT}:server/pipeline/series.py"],
                         check=True, capture_output=True, text=True).stdout
    mod = types.ModuleType("old_series")
    sys.modules["old_series"] = mod
    exec(compile(src, f"{OLD_COMMIT}:server/pipeline/series.py", "exec"), mod.__dict__)
    return mod


def motion(rng: np.random.Generator) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """Displacement (m) and velocity (m/day) of a creeping slope: background, seasonal term, a melt surge."""
    v0 = rng.uniform(0.0005, 0.004)
    amp, period, phase = rng.uniform(0.0, 0.6) * v0, 365.0, rng.uniform(0, 2 * np.pi)
    surge_v, surge_t, surge_w = rng.uniform(0.006, 0.02), rng.uniform(90, 270), rng.uniform(10, 30)
    omega = 2 * np.pi / period

    def velocity(t: np.ndarray) -> np.ndarray:
        return np.asarray(v0 + amp * np.sin(omega * t + phase) + surge_v * np.exp(-(((t - surge_t) / surge_w) ** 2)))

    fine = np.arange(-1.0, 400.0, 0.05)
    disp = np.concatenate([[0.0], np.cumsum(0.5 * (velocity(fine[1:]) + velocity(fine[:-1])) * 0.05)])

    def displacement(t: np.ndarray) -> np.ndarray:
        return np.asarray(np.interp(t, fine, disp))

    return displacement, velocity


def camera_series(rng: np.random.Generator) -> dict[str, Any]:
    """Epochs every 2 days with gaps, 2 cm noise and 5 % gross errors."""
    displacement, velocity = motion(rng)
    t = np.arange(0.0, 365.0, 2.0) + rng.uniform(-0.2, 0.2, 183)
    keep = rng.random(t.size) > 0.10
    for _ in range(int(rng.integers(2, 6))):
        g0 = rng.uniform(0, 350)
        keep &= ~((t > g0) & (t < g0 + rng.uniform(4, 20)))
    t = t[keep]
    clean = displacement(t)
    y = clean + rng.normal(0, 0.02, t.size)
    bad = rng.random(t.size) < 0.05
    y[bad] += rng.choice([-1.0, 1.0], int(bad.sum())) * rng.uniform(0.1, 0.5, int(bad.sum()))
    ref = np.array([line_fit(t, clean, i)[0] for i in range(t.size)])

    def causal_ref(i: int) -> float:
        return line_fit(t[: i + 1], clean[: i + 1], i)[0]

    return {"t": t, "y": y, "truth": velocity(t), "line_ref": ref, "causal_ref": causal_ref}


def gnss_series(rng: np.random.Generator) -> dict[str, Any]:
    """The issue's protocol on a GNSS-like daily series: every 2nd day, 2 cm noise added."""
    displacement, velocity = motion(rng)
    daily_t = np.arange(0.0, 365.0, 1.0)
    daily = displacement(daily_t) + rng.normal(0, 0.003, daily_t.size) + np.cumsum(rng.normal(0, 0.001, daily_t.size))
    sub = np.arange(0, daily_t.size, 2)
    t = daily_t[sub]
    y = daily[sub] + rng.normal(0, 0.02, sub.size)
    ref = np.array([line_fit(daily_t, daily, int(i))[0] for i in sub])

    def causal_ref(i: int) -> float:
        j = int(sub[i])
        return line_fit(daily_t[: j + 1], daily[: j + 1], j)[0]

    return {"t": t, "y": y, "truth": velocity(t), "line_ref": ref, "causal_ref": causal_ref}


def line_fit(t: np.ndarray, y: np.ndarray, i: int, at: float | None = None) -> tuple[float, float]:
    """Plain LS line over the 30-day window of epoch i (the new estimator's window): slope and OLS sigma."""
    at = float(t[i]) if at is None else at
    lo, hi = window_of(t, at, DEFAULT_WINDOW_DAYS)
    sel = (t >= lo) & (t <= hi)
    if sel.sum() < 4:  # np.polyfit's covariance needs two residual degrees of freedom
        return float("nan"), float("nan")
    coef, cov = np.polyfit(t[sel] - at, y[sel], 1, cov=True)
    return float(coef[0]), float(np.sqrt(cov[0, 0]))


def new_estimate(t: np.ndarray, y: np.ndarray, i: int) -> tuple[float, float]:
    """The new estimator at epoch i."""
    e = kinematics_at(t, y, float(t[i]))
    if e.velocity_m_per_day is None or e.velocity_sigma_m_per_day is None:
        return float("nan"), float("nan")
    return e.velocity_m_per_day, e.velocity_sigma_m_per_day


def old_chain_all(old: types.ModuleType, t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pre-#29 chain over a whole series; NaN where it gave nothing or raised."""
    ma = old.robust_moving_average(t, y, window_days=7.0)
    try:
        kin = old.velocity_acceleration(t, ma.value, ma.sigma if np.isfinite(ma.sigma).any() else None,
                                        window_days=14.0, exclude=ma.rejected)
    except ValueError:  # "math domain error" on gappy series (issue #29)
        return np.full(t.size, np.nan), np.full(t.size, np.nan)
    return np.asarray(kin.velocity), np.asarray(kin.velocity_sigma)


def stats(est: np.ndarray, sig: np.ndarray | None, ref: np.ndarray) -> dict[str, Any]:
    """RMS error (mm/day), estimated fraction, band coverage."""
    ok = np.isfinite(est) & np.isfinite(ref)
    out: dict[str, Any] = {"n": int(ok.sum()), "estimated_fraction": round(float(ok.mean()), 3)}
    if not ok.any():
        return out
    err = est[ok] - ref[ok]
    out["rms_mm_per_day"] = round(1e3 * float(np.sqrt(np.mean(err**2))), 3)
    out["median_abs_mm_per_day"] = round(1e3 * float(np.median(np.abs(err))), 3)
    if sig is not None:
        s = sig[ok]
        good = np.isfinite(s) & (s > 0)
        z = np.abs(err[good]) / s[good]
        out["cover_1sigma_pct"] = round(100 * float(np.mean(z <= 1.0)), 1)
        out["cover_1.96sigma_pct"] = round(100 * float(np.mean(z <= 1.96)), 1)
    return out


def run(kind: str, n_series: int, seed: int, old: types.ModuleType) -> dict[str, Any]:
    """Every method on n_series series of one kind, against both references, whole-series and causal."""
    rng = np.random.default_rng(seed)
    make = camera_series if kind == "camera" else gnss_series
    acc: dict[str, dict[str, list[np.ndarray]]] = {}
    old_failures = 0
    timing = {"new_s": 0.0, "old_chain_s": 0.0}

    def add(method: str, key: str, arr: np.ndarray) -> None:
        acc.setdefault(method, {}).setdefault(key, []).append(arr)

    for _ in range(n_series):
        s = make(rng)
        t, y = s["t"], s["y"]
        n = t.size
        t0 = time.perf_counter()
        nv, ns = np.array([new_estimate(t, y, i) for i in range(n)]).T
        timing["new_s"] += time.perf_counter() - t0
        lv, ls = np.array([line_fit(t, y, i) for i in range(n)]).T
        t0 = time.perf_counter()
        ov, osg = old_chain_all(old, t, y)
        timing["old_chain_s"] += time.perf_counter() - t0
        old_failures += int(np.isnan(ov).all())
        bd = np.r_[np.nan, np.diff(y) / np.diff(t)]
        for method, v, sg in (("new", nv, ns), ("line30", lv, ls), ("old_chain", ov, osg), ("old_server", bd, None)):
            add(method, "v", v)
            add(method, "s", np.full(n, np.nan) if sg is None else sg)
        # causal: every 5th epoch from day 30 on, estimated from the epochs up to it
        idx = [i for i in range(n) if t[i] >= 30.0][::5]
        cv: list[float] = []
        cs: list[float] = []
        clv: list[float] = []
        cls: list[float] = []
        cov_: list[float] = []
        cos_: list[float] = []
        for i in idx:
            tt, yy = t[: i + 1], y[: i + 1]
            e_v, e_s = new_estimate(tt, yy, i)
            cv.append(e_v)
            cs.append(e_s)
            a, b = line_fit(tt, yy, i)
            clv.append(a)
            cls.append(b)
            o_v, o_s = old_chain_all(old, tt, yy)
            cov_.append(float(o_v[-1]))
            cos_.append(float(o_s[-1]))
        causal: list[tuple[str, list[float], list[float] | None]] = [
            ("new", cv, cs), ("line30", clv, cls), ("old_chain", cov_, cos_), ("old_server", bd[idx].tolist(), None)]
        for method, vals, sgs in causal:
            add(method, "cv", np.asarray(vals))
            add(method, "cs", np.full(len(idx), np.nan) if sgs is None else np.asarray(sgs))
        add("_ref", "truth", s["truth"])
        add("_ref", "line_ref", s["line_ref"])
        add("_ref", "ctruth", s["truth"][idx])
        add("_ref", "cline_ref", np.array([s["causal_ref"](i) for i in idx]))
    refs = {k: np.concatenate(v) for k, v in acc.pop("_ref").items()}
    result: dict[str, Any] = {"series": n_series, "epochs": int(refs["truth"].size), "old_chain_raised": old_failures,
                              "seconds": {k: round(v, 2) for k, v in timing.items()}, "methods": {}}
    for method, parts in acc.items():
        v, sg = np.concatenate(parts["v"]), np.concatenate(parts["s"])
        c_v, c_s = np.concatenate(parts["cv"]), np.concatenate(parts["cs"])
        has_sigma = method != "old_server"
        result["methods"][method] = {
            "all_vs_truth": stats(v, sg if has_sigma else None, refs["truth"]),
            "all_vs_line_ref": stats(v, sg if has_sigma else None, refs["line_ref"]),
            "causal_vs_truth": stats(c_v, c_s if has_sigma else None, refs["ctruth"]),
            "causal_vs_line_ref": stats(c_v, c_s if has_sigma else None, refs["cline_ref"]),
        }
    return result


def markdown(rep: dict[str, Any]) -> str:
    """The report as Markdown tables."""
    lines = ["# Velocity and its uncertainty on camera-like series (issue #29 part 5)", "",
             f"Machine: {rep['machine']['cpus']} cores, {rep['machine']['cpu']}; seed {rep['seed']}; "
             f"30-day window; command `{rep['command']}`.", "",
             "Methods: `old_chain` = 7-day robust average + 14-day local quadratic (before #29, from git "
             f"{OLD_COMMIT}); `old_server` = backward difference of two epochs (what the API and alerts used); "
             "`new` = server.pipeline.series.kinematics_at (now used by products, server, API, alerts); "
             "`line30` = plain least-squares line over the same window with its OLS sigma.", "",
             "`all` = every epoch with the whole series known (products); `causal` = every 5th epoch from day 30, "
             "estimated from the epochs up to it (what the alert rules see). `truth` = the motion's instantaneous "
             "velocity; `line_ref` = a 30-day line fit of the noise-free motion (camera) or of the daily GNSS "
             "(gnss_like, the issue's reference). RMS in mm/day; coverage in % (nominal 68.3 / 95.0).", ""]
    for kind, res in rep["runs"].items():
        lines += [f"## {kind}: {res['series']} series, {res['epochs']} epochs; old chain raised on "
                  f"{res['old_chain_raised']} series; new estimator {res['seconds']['new_s']} s", ""]
        lines += ["| method | scope | reference | estimated | RMS | median abs | 1 sigma | 1.96 sigma |",
                  "|---|---|---|---|---|---|---|---|"]
        for method, scopes in res["methods"].items():
            for scope, st in scopes.items():
                sc, ref = scope.split("_vs_")
                lines.append(f"| {method} | {sc} | {ref} | {st.get('estimated_fraction', '')} | "
                             f"{st.get('rms_mm_per_day', '')} | {st.get('median_abs_mm_per_day', '')} | "
                             f"{st.get('cover_1sigma_pct', '-')} | {st.get('cover_1.96sigma_pct', '-')} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> int:
    """Run both series kinds and write the reports."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--series", type=int, default=20, help="series per kind (default 20)")
    ap.add_argument("--seed", type=int, default=29)
    ap.add_argument("--tag", default="series_kinematics", help="report name")
    args = ap.parse_args()
    old = old_module()
    rep: dict[str, Any] = {"bench": "series_kinematics", "seed": args.seed, "machine": machine(numpy=np.__version__),
                           "command": " ".join(["bench/series_kinematics.py", *sys.argv[1:]]),
                           "window_days": DEFAULT_WINDOW_DAYS, "runs": {}}
    for k, kind in enumerate(("camera", "gnss_like")):
        rep["runs"][kind] = run(kind, args.series, args.seed + k, old)
        print(kind, json.dumps({m: v["all_vs_truth"] for m, v in rep["runs"][kind]["methods"].items()}), flush=True)
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / f"{args.tag}.json").write_text(json.dumps(rep, indent=1, allow_nan=False) + "\n")
    (REPORTS / f"{args.tag}.md").write_text(markdown(rep))
    print(f"wrote {REPORTS / (args.tag + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
