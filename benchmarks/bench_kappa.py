"""κ in the corrected fit: held at 0 (the default since stop 35) against free (issue 7).

The single-scattering fit frees κ, the log ratio of the extinction that shapes the glow to
the one that dims the bulb (fit.problem), because multiple scattering reshapes the glow's
fall-off. The corrected fit models that fall-off, so κ's truth there is 0; free, it takes up
the Monte Carlo noise of the far rings, where the excess is as bright as the single glow.
This benchmark measures what that freedom costs: several Monte Carlo photographs of each
material at 22-26 % multiple scattering (shampoo, espresso at their published dilutions,
64×64 pixels, 8192 paths per pixel, the camera simulator's TIFF stacks), each fitted by the
whole corrected iteration (``fit.multiple.fit_with_ms_correction``, `dilumen fit`'s settings)
twice, with the same correction seeds: κ = 0 and κ free (prior std 1, the problem's own).
The mean error over photographs says whether an estimator is biased; the spread against the
reported std whether that std is honest.

Run: ``python benchmarks/bench_kappa.py [WORKDIR]`` (a WORKDIR keeps the photographs and
the fits: a second run reports them).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

import bench_multiple
from dilumen.cli import DOMINANT_SPP, FIT_SPP

CASES = [c for c in bench_multiple.CASES if c[0] in ("shampoo", "espresso")]
PHOTOS = 6  # per material: bench_multiple's photograph and five of other seeds
# label: (cache file name, MsSettings changed from `dilumen fit`'s)
VARIANTS = {"κ = 0": ("fixed", {}), "κ free": ("free", {"kappa_std": None})}


def _photo(work: Path, case: tuple, k: int) -> Path:
    """The k-th photograph of a case (0: bench_multiple's seed, else 5000 + 37 k)."""
    label = case[0]
    seed = 21 + 100 * bench_multiple.CASES.index(case) if k == 0 else 5000 + 37 * k
    folder = work / label.replace(" ", "_") / f"p{k}"
    if not (folder / "measurement.bundle").exists():
        bench_multiple._case(folder.parent, f"p{k}", case[1], case[2], case[3], seed=seed, modes=(),
                             resolution=bench_multiple.RESOLUTION)
    return folder


def _fit(folder: Path, variant: str) -> dict:
    """The corrected fit of one photograph (cached in the folder as kappa_<variant>.json)."""
    cache = folder / f"kappa_{VARIANTS[variant][0]}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    from data_synthetic.montecarlo import render_glow_orders
    from fit import build_problem, fit_least_squares
    from fit.lsq import physical_std
    from fit.multiple import _physical, fit_settings, fit_with_ms_correction
    from model import load_setup
    from model.bundle import read_bundle

    problem = build_problem(load_setup(folder / "setup.toml"), read_bundle(folder / "measurement.bundle"),
                            read_bundle(folder / "reference.bundle"))
    truth = json.loads((folder / "synth" / "truth.json").read_text())["tank"]
    true = np.array([[truth[c]["sigma_s"], truth[c]["sigma_t"], truth[c]["g"]] for c in problem.channels])
    seed = 300 + 100 * (zlib.crc32(str(folder.relative_to(folder.parents[1])).encode()) % 1000)
    settings = dataclasses.replace(fit_settings(FIT_SPP, 128, seed, DOMINANT_SPP), **VARIANTS[variant][1])
    t0 = time.perf_counter()
    fitted = fit_with_ms_correction(problem, functools.partial(render_glow_orders, tallies=True), settings,
                                    single=fit_least_squares(problem))
    est, std = _physical(fitted.lsq.q), physical_std(fitted.lsq.cov, fitted.lsq.q)
    out = {"seed": seed, "seconds": time.perf_counter() - t0, "converged_at": fitted.converged_at,
           "error": [[est[i, 0] / true[i, 0] - 1, est[i, 1] / true[i, 1] - 1, est[i, 2] - true[i, 2]]
                     for i in range(len(true))],
           "std": [[std[i, 0] / true[i, 0], std[i, 1] / true[i, 1], std[i, 2]] for i in range(len(true))],
           "kappa": fitted.lsq.q[:, 4].tolist()}
    tmp = cache.with_suffix(".tmp")
    tmp.write_text(json.dumps(out) + "\n")
    tmp.replace(cache)
    return out


def _rows(fits: list[dict]) -> dict:
    err = np.array([f["error"] for f in fits])  # (n, C, 3): σs, σt relative, g absolute
    std = np.array([f["std"] for f in fits])
    n = len(fits)
    return {"n": n, "mean": err.mean(0), "se": err.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros_like(err[0]),
            "rms": np.sqrt((err**2).mean((0, 1))), "std": std.mean((0, 1)),
            "covered": (np.abs(err) <= 1.645 * std).sum((0, 1)), "of": err.shape[0] * err.shape[1],
            "within": int(np.sum((np.abs(err[..., 0]) <= 0.03) & (np.abs(err[..., 1]) <= 0.03))),
            "kappa": float(np.mean([f["kappa"] for f in fits])),
            "converged": sum(f["converged_at"] is not None and f["converged_at"] <= 5 for f in fits),
            "seconds": float(np.mean([f["seconds"] for f in fits]))}


def _text(results: dict) -> str:
    lines = []
    for label, by_variant in results.items():
        for variant, r in by_variant.items():
            mean_s = " / ".join(f"{m:+.1%} ± {s:.1%}" for m, s in zip(r["mean"][:, 0], r["se"][:, 0]))
            mean_t = " / ".join(f"{m:+.1%}" for m in r["mean"][:, 1])
            lines.append(
                f"| {label} | {variant} | {r['n']} | {mean_s} | {r['rms'][0]:.1%} / {r['std'][0]:.1%} | {mean_t} | "
                f"{r['rms'][1]:.1%} / {r['std'][1]:.1%} | {r['rms'][2]:.4f} / {r['std'][2]:.4f} | "
                f"{r['covered'][0]} / {r['covered'][1]} / {r['covered'][2]} of {r['of']} | {r['within']} of {r['of']} | "
                f"{r['kappa']:+.3f} | {r['converged']} of {r['n']} | {r['seconds']:.0f} s |")
    return f"""## κ in the corrected fit: held at 0 against free (issue 7)

Monte Carlo photographs of shampoo (240 ml) and espresso (8 ml) in 23 l, 22-26 % multiple
scattering, {bench_multiple.RESOLUTION[0]}×{bench_multiple.RESOLUTION[1]} pixels, 8192 paths per pixel (bench_multiple's photograph and
others of other seeds), each fitted by the whole corrected iteration ({FIT_SPP} paths per
correction, `dilumen fit`'s settings) twice with the same correction seeds: κ = 0 (the
default since stop 35) and κ free (prior std 1). Per channel R / G / B: σs's mean error over
the photographs ± its standard error; rms error / mean reported std over all channels; the
truth within the 90 % interval (σs / σt / g); σs and σt both within 3 %; time, the mean
corrected fit's (timed beside whatever else ran on the machine: bench multiple's times are
the speed benchmark).

| material | κ | photos | σs mean error R / G / B | σs rms / std | σt mean error | σt rms / std | g rms / std | within 90 % | within 3 % | mean κ | converged | time |
|---|---|---|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(lines)}
"""


def run(work: Path | None = None) -> str:
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"]) / "kappa"
    if work is None:
        with tempfile.TemporaryDirectory(prefix="dilumen-kappa-") as tmp:
            return run(Path(tmp))
    results = {}
    for case in CASES:
        folders = [_photo(work, case, k) for k in range(PHOTOS)]
        results[case[0]] = {v: _rows([_fit(f, v) for f in folders]) for v in VARIANTS}
    return _text(results)


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None))
