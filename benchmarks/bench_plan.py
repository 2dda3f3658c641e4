"""`dilumen plan`'s recommendation, rendered and fitted, against the published dilution (issue 7).

For lowfat milk in the default tank (bench_multiple's resolution): `dilumen plan` (planned
for the corrected fit, its default) picks an amount; Monte Carlo photographs (all orders,
camera simulator, `dilumen measure`) at that amount and at the published 16 ml in 23 l are
fitted by `dilumen fit`, single scattering with the check and with the correction (at 16 ml
from bench_multiple's work folder when it is there). The recommendation, fitted as it was
planned for, should be at least as accurate as the published dilution's better fit.

Since stop 29 the plan, planned for the corrected fit, recommends 17.9 ml, near the
published 16 ml (before, 2.68 ml): the two are then within each other's noise, and one fit
of each says little about which is better (at 17.9 ml σs −2.6 / −2.0 / −1.1 %, at 16 ml
−0.8 / −0.6 / −0.4 %, with R's std 2.1 % at both). The photographs' own Monte Carlo noise
(8192 paths per pixel) is most of the fits' residual: the reduced χ² with the camera's
variances is 41–46.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_multiple  # noqa: E402
from dilumen.cli import main as dilumen  # noqa: E402

MATERIAL, PUBLISHED_ML = "Lowfat Milk", 16.0
# Paths per pixel of the photographs, bench_multiple's (at 1024 the planned amount's photo held
# 11x the camera's noise, reduced chi-square 121)
PHOTO_SPP = next(spp for label, material, ml, spp in bench_multiple.CASES if material == MATERIAL)


def _worst(rows: list[dict]) -> dict:
    return {k: max(abs(r[k]) for r in rows) for k in ("sigma_s", "sigma_t", "g")}


def run(work: Path | None = None) -> str:
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"])
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="dilumen-plan-")
        work = Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    setup = work / "plan_setup.toml"
    import tomllib

    from model import DEFAULT_SETUP_TOML, parse_setup, scene_to_toml

    data = tomllib.loads(DEFAULT_SETUP_TOML)
    data["camera"]["resolution"] = list(bench_multiple.RESOLUTION)
    setup.write_text(scene_to_toml(parse_setup(data, "benchmark setup")))
    if dilumen(["plan", "--setup", str(setup), "--material", MATERIAL, "--out", str(work / "plan.json")]) != 0:
        raise RuntimeError("dilumen plan failed")
    plan = json.loads((work / "plan.json").read_text())
    best = plan["recommended"]
    volume = round(best["volume_ml"], 3)
    # the amount in the folder's name: a work folder reused after the plan changed must not
    # hand the photos of another amount to this one
    planned = bench_multiple._case(work, f"planned milk {volume:g} ml", MATERIAL, volume, PHOTO_SPP, seed=41)
    # bench_multiple's photographs and fits of the published dilution, when they are there
    published = bench_multiple._case(work, "lowfat milk", MATERIAL, PUBLISHED_ML, PHOTO_SPP, seed=25, reuse_fits=True)
    if tmp is not None:
        tmp.cleanup()
    w_single, w_pub, w_cor = _worst(planned["check"]), _worst(published["check"]), _worst(published["correct"])
    w_corrected = _worst(planned["correct"])
    planned_for = plan["fit"]
    w_plan = w_corrected if planned_for == "corrected" else w_single
    exp = best["channels"]

    def fmt(w, key=None):
        if key is not None:
            return f"{w[key]:.3f}" if key == "g" else f"{w[key]:.1%}"
        return f"{w['sigma_s']:.1%} / {w['sigma_t']:.1%} / {w['g']:.3f}"

    names = {"sigma_s": "σs", "sigma_t": "σt", "g": "g"}
    w_best = {k: min(w_pub[k], w_cor[k]) for k in names}  # the published dilution's better fit
    better = [names[k] for k in names if w_plan[k] <= w_best[k]]
    worse = [f"{names[k]} ({fmt(w_plan, k)} against {fmt(w_best, k)} at {PUBLISHED_ML:g} ml)"
             for k in names if names[k] not in better]
    verdict = (f"at least as accurate as the published dilution in {' and '.join(better) or 'nothing'}"
               + (f"; **not** in {', '.join(worse)}" if worse else ""))
    return f"""## `dilumen plan` against the published dilution (issue 7)

`dilumen plan --material "{MATERIAL}"` (planned for the {planned_for} fit) on the default tank at {bench_multiple.RESOLUTION[0]}×{bench_multiple.RESOLUTION[1]}
recommends **{best['volume_ml']:.3g} ml** in 23 l (expected std of σs
{100 * max(v['std_sigma_s_relative'] for v in exp.values()):.2f} %, of σt
{100 * max(v['std_sigma_t_relative'] for v in exp.values()):.1f} %, multiple scattering
{100 * max(v['multiple_scattering_fraction'] for v in exp.values()):.1f} %, {best['frames']} frames); multiple
scattering stays below 5 % up to {plan['ms_limit_ml']:.3g} ml. Both amounts rendered with all orders
({planned['spp']} and {published['spp']} paths per pixel), taken by the camera simulator, merged and fitted; worst channel's
|error| of σs / σt / g:

| amount | fit | worst σs / σt / g |
|---|---|---|
| {volume:g} ml (plan) | single scattering | {fmt(w_single)} |
| {volume:g} ml (plan) | corrected | {fmt(w_corrected)} |
| {PUBLISHED_ML:g} ml (published) | single scattering | {fmt(w_pub)} |
| {PUBLISHED_ML:g} ml (published) | corrected | {fmt(w_cor)} |

The recommendation, fitted {'with the correction' if planned_for == 'corrected' else 'with single scattering'}
as it was planned for, is {verdict}.
"""


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None))
