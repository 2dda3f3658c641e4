"""`dilumen plan`'s recommendation, rendered and fitted, against the published dilution (issue 7).

For lowfat milk, espresso and lowfat soy milk in the default tank (bench_multiple's resolution): `dilumen
plan --photo-spp N`, planned for the corrected fit and for this benchmark's photographs —
Monte Carlo renders of N paths per pixel, whose render noise `dilumen plan` adds to the
camera's (fit.plan.render_noise) — picks an amount; photographs at that amount and at the
published one (all orders, the camera simulator, `dilumen measure`), each in 6
independent renders, are fitted by `dilumen fit`, single scattering and corrected (at the
published amount the first replicate's photographs are bench_multiple's case, reused when there).
Where the published amount is near the plan's best (lowfat milk, espresso: the plan expects
a measure within 30 % of the best's), a handful of photographs cannot tell the two apart and a tie
is what the plan predicts; lowfat soy milk's published 16 ml is far from it in this tank (σt's
expected std 3.0 % against 0.7 % at the recommended 82 ml), which photographs can tell.
The recommendation should be at least as accurate as the published dilution: the rms of
its errors over channels and replicates, and the std its fits report, no larger; the ratio
of the two mean square errors is given with its 90 % interval (``_ms_ratio``). Plans and
fits are those of `dilumen plan` and `dilumen fit` with their defaults (2048 paths per pixel
per correction, κ = 0; the plan's finalists from 1024 paths, fit.plan.plan_dilution).

Why the photographs' render noise is planned for: it, not the camera's, is most of their
noise where multiple scattering is strong — at 8192 paths per pixel a pixel's variance
about its tank's mirror images is 3× the camera's at 2.7 ml of lowfat milk, 6× for espresso
at 8 ml, 40× at 18.5 ml and 45–150× for lowfat milk at 16–18 ml (B to R) — and it grows
with the amount. Planned for a camera alone (`dilumen plan` without --photo-spp), the plan
recommends 16 ml of lowfat milk here too, and 27.1 ml of espresso; a fit of this
benchmark's photographs of an amount where they are much noisier than a camera's would
measure the renderer, not the plan. The plan minimises the worst of σs's, σt's and 1 − g's
relative error (fit.plan); weighing σs and σt alone it had recommended 27.1 ml of espresso
for these photographs too, where two photographs gave an rms error of σs / σt 1.6 / 0.7 %
against 2.0 / 1.2 % at 8 ml, but of g 0.0023 against 0.0012.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_multiple  # noqa: E402
from dilumen.cli import main as dilumen  # noqa: E402

# (material, bench_multiple's label and seed of its published dilution, the planned case's
# folder prefix, the plans' JSON for this benchmark's photographs and for a camera, photographs
# of each amount: espresso's recommendation was not the published amount, and with five each
# g's rms errors, of 15 values, 0.0015 and 0.0011, differed by about their own sampling error;
# 7 until stop 35, 6 since, and lowfat milk's 3, then 4, 6 since stop 41: with 4 a tie).
# Lowfat soy milk (stop 50): of the four materials scanned by the plan's grid alone (soy milk,
# shampoo, white grapefruit juice, Head & Shoulders), the one whose published amount the plan
# finds farthest from its best in this tank (the plan's measure 3.2 % against 0.69 %; shampoo
# 3.5 % against 1.1 % but at 4.4 l in 23); at 16 ml its glow attenuates little
# (σt·depth 0.35–0.69), so σt is weakly measured. Lowfat milk's and espresso's published
# amounts are near their best here, where a tie is the expected outcome.
CASES = [("Lowfat Milk", "lowfat milk", 25, "planned milk", "plan_photos.json", "plan.json", 6),
         ("Espresso", "espresso", 221, "planned espresso", "plan_espresso_photos.json", "plan_espresso.json", 6),
         ("Lowfat Soy Milk", "lowfat soy milk", 301, "planned soy milk", "plan_soy_photos.json", "plan_soy.json", 6)]
PLANNED_SEED = 41
# The fit planned for and run: `dilumen fit`'s default paths per correction (stop 34 and
# before, this benchmark used 1024)
FIT_SPP = bench_multiple.MS_SPP
CORRECT = "correct"  # bench_multiple._case's mode (its fit in fit_correct, as bench_multiple's own)
NAMES = {"sigma_s": "σs", "sigma_t": "σt", "g": "g"}


def _plan(work: Path, setup: Path, material: str, name: str, reuse: bool, photo_spp: int | None,
          extra: tuple = ()) -> dict:
    path = work / name
    if not (reuse and path.exists()):
        argv = ["plan", "--setup", str(setup), "--material", material, "--fit-ms-spp", str(FIT_SPP), "--out", str(path),
                *extra]
        if dilumen(argv + (["--photo-spp", str(photo_spp)] if photo_spp else [])) != 0:
            raise RuntimeError("dilumen plan failed")
    return json.loads(path.read_text())


def _replicates(work: Path, label: str, material: str, volume: float, spp: int, seed: int, reuse: bool,
                n: int) -> list:
    """``n`` cases of one amount: independent photographs (render and camera seeds) and
    corrections (the fit's --seed), the first in the folder ``label``."""
    return [bench_multiple._case(work, label if k == 0 else f"{label} seed {seed + k}", material, volume, spp,
                                 seed=seed + k, reuse_fits=reuse, modes=("check", CORRECT)) for k in range(n)]


def _summary(cases: list, mode: str) -> dict:
    """rms of the errors over channels and replicates, mean reported std, and how many lie
    within their 90 % intervals (±1.645 std)."""
    rows = [r for c in cases for r in c[mode]]
    out = {"n": len(rows)}
    for k in NAMES:
        err = np.array([r[k] for r in rows])
        std = np.array([r[f"{k}_std"] for r in rows])
        out[k] = float(np.sqrt(np.mean(err**2)))
        out[f"{k}_std"] = float(np.mean(std))
        out[f"{k}_in90"] = int(np.sum(np.abs(err) <= 1.645 * std))
    # photographs whose correction converged within 5 corrections (bench_multiple's target)
    done = [(c[mode][0]["correction"] or {}) for c in cases]
    out["converged"] = sum(bool(d.get("converged", True)) and (d.get("converged_at") or 0) <= 5 for d in done)
    out["photos"] = len(cases)
    return out


def _measure(cases: list, mode: str, g_natural: np.ndarray) -> float:
    """The plan's measure (fit.plan.worst_relative_error) of the fits' errors, per channel
    the rms over photographs."""
    from fit.plan import worst_relative_error

    rms = {k: np.sqrt(np.mean([[r[k] ** 2 for r in c[mode]] for c in cases], axis=0)) for k in NAMES}  # (C,)
    return worst_relative_error(rms["sigma_s"], rms["sigma_t"], rms["g"], g_natural)


def _ms_ratio(planned: dict, published: dict, key: str, level: float = 0.90) -> tuple[float, float, float]:
    """The mean square error of ``key`` of the ``planned`` fits over that of the ``published``
    ones (``_summary``s), and its ``level`` interval: each a mean of n squared errors about
    the truth, the ratio of the true ones lies within R / F(1 ∓ level)/2 of the F(n₁, n₂)
    distribution (channels of one photograph taken as independent)."""
    from scipy.stats import f as fisher_f

    ratio = (planned[key] / published[key]) ** 2  # rms² is the mean square error
    n_a, n_b = planned["n"], published["n"]
    tail = 0.5 * (1.0 - level)
    return (ratio, ratio / float(fisher_f.ppf(1.0 - tail, n_a, n_b)), ratio / float(fisher_f.ppf(tail, n_a, n_b)))


def _fmt(s: dict, key: str) -> str:
    return f"{s[key]:.4f}" if key.startswith("g") else f"{s[key]:.1%}"


def _material(work: Path, setup: Path, material: str, label: str, seed: int, prefix: str, photos_plan: str,
              camera_plan: str, replicates: int, reuse: bool) -> dict:
    from model.materials import find_material

    # the published amount from the table; the photographs' paths as bench_multiple's
    published_ml = float(find_material(material).volume_ml)
    spp = next((n for lab, mat, ml, n in bench_multiple.CASES if mat == material), bench_multiple.CASES[0][3])
    plan = _plan(work, setup, material, photos_plan, reuse, spp)
    camera = _plan(work, setup, material, camera_plan, reuse, None, ("--refine", "0"))  # the grid alone, for time
    volume = round(plan["recommended"]["volume_ml"], 3)
    published = _replicates(work, label, material, published_ml, spp, seed, reuse=True, n=replicates)
    same = abs(volume - published_ml) < 1e-6
    # the amount in the folder's name: a work folder reused after the plan changed must not
    # hand the photos of another amount to this one
    planned = published if same else _replicates(work, f"{prefix} {volume:g} ml", material, volume, spp,
                                                 PLANNED_SEED, reuse, replicates)
    return {"material": material, "plan": plan, "camera": camera, "volume": volume, "published_ml": published_ml,
            "spp": spp, "same": same, "planned": planned, "published": published,
            "g_natural": np.asarray(find_material(material).g, float)}


def run(work: Path | None = None) -> str:
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"])
    reuse = bool(os.environ.get("DILUMEN_BENCH_REUSE"))  # with a WORKDIR: report the plans and fits already there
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
    # DILUMEN_BENCH_PLAN_MATERIALS="Lowfat Milk": re-run only these (comma-separated); the
    # section then says which were left out
    chosen, left_out = bench_multiple.chosen_cases("DILUMEN_BENCH_PLAN_MATERIALS", CASES)
    cases = [_material(work, setup, *c, reuse=reuse) for c in chosen]
    if tmp is not None:
        tmp.cleanup()
    rows, verdicts, cameras = [], [], []
    for c in cases:
        best, pub = c["plan"]["recommended"], c["plan"]["published"]
        for what, amount, reps, row in (("recommended", c["volume"], c["planned"], best),
                                        ("published", c["published_ml"], c["published"], pub)):
            if what == "published" and c["same"]:
                continue
            single, corrected = _summary(reps, "check"), _summary(reps, CORRECT)
            expected = "/".join(f"{100 * max(v[f'std_{k}_relative'] for v in row['channels'].values()):.2f}"
                                for k in ("sigma_s", "sigma_t"))
            ms = max(v["multiple_scattering_fraction"] for v in row["channels"].values())
            label = "recommended = published" if c["same"] else what
            measure = f"{100 * row['expected_relative_error']:.2f} / {100 * _measure(reps, CORRECT, c['g_natural']):.2f} %"
            rows.append(f"| {c['material']} | {label} {amount:g} ml | {expected} % ({ms:.0%}) | {measure} | "
                        f"{' / '.join(_fmt(single, k) for k in NAMES)} | "
                        f"{' / '.join(_fmt(corrected, k) for k in NAMES)} | "
                        f"{' / '.join(_fmt(corrected, k + '_std') for k in NAMES)} | "
                        f"{' / '.join(str(corrected[k + '_in90']) for k in NAMES)} of {corrected['n']} | "
                        f"{corrected['converged']} of {corrected['photos']} |")
        cam = c["camera"]["recommended"]
        cameras.append(f"{c['material']} {cam['volume_ml']:.3g} ml (expected std "
                       f"{100 * max(v['std_sigma_s_relative'] for v in cam['channels'].values()):.2f} %)")
        if c["same"]:
            verdicts.append(f"{c['material']}: the plan recommends the published amount itself")
            continue
        p, q = _summary(c["planned"], CORRECT), _summary(c["published"], CORRECT)
        better = [NAMES[k] for k in NAMES if p[k] <= q[k]]
        worse = [f"{NAMES[k]} ({_fmt(p, k)} against {_fmt(q, k)})" for k in NAMES if p[k] > q[k]]
        stds = [NAMES[k] for k in NAMES if p[f"{k}_std"] <= q[f"{k}_std"]]
        mp, mq = (_measure(r, CORRECT, c["g_natural"]) for r in (c["planned"], c["published"]))
        ratios = ", ".join(f"{NAMES[k]} {r:.2f} ({lo:.2f}–{hi:.2f})"
                           for k in NAMES for r, lo, hi in [_ms_ratio(p, q, k)])
        verdicts.append(f"{c['material']}: rms error at least as small in {', '.join(better) or 'nothing'}"
                        + (f", **not** in {', '.join(worse)}" if worse else "")
                        + f"; in the plan's measure {100 * mp:.2f} % against {100 * mq:.2f} % "
                        + ("(at least as accurate)" if mp <= mq else "(**less** accurate)")
                        + f"; reported std at least as small in {', '.join(stds) or 'nothing'}; mean square "
                        f"error recommended over published (90 % interval) {ratios}")
    spp = cases[0]["spp"]
    return f"""## `dilumen plan` against the published dilution (issue 7)

`dilumen plan --material M --photo-spp {spp} --fit-ms-spp {FIT_SPP}` (planned for the corrected fit, `dilumen fit
--ms-spp {FIT_SPP}` as run here — its default —, and for this
benchmark's photographs: Monte Carlo renders of {spp} paths per pixel, whose render noise
the plan adds to the camera's, `fit.plan.render_noise`) on the default tank at
{bench_multiple.RESOLUTION[0]}×{bench_multiple.RESOLUTION[1]}; the recommended and the published amounts rendered with all
orders, {" or ".join(f"{c[-1]} ({c[0].lower()})" for c in chosen)} independent photographs of each (render and camera
seeds, and the corrections' seeds), taken by the camera simulator, merged and fitted by `dilumen fit`. Plan: its expected std of σs / σt,
worst channel (its multiple-scattering share); the plan's measure, the worst of σs's, σt's and
g's over 1 − g relative errors, worst channel: the plan's expected / the corrected fits' (per
channel the rms over photographs). Fits: rms over channels and photographs of the
errors of σs / σt (relative) / g (absolute); the corrected fits' mean reported std and how many
errors lie within ±1.645 reported std; converged: the corrected fits that converged within 5
corrections.

| material | amount | plan: std (MS) | plan's measure: expected / fits | single: rms | corrected: rms | corrected: mean std | within 90 % | converged |
|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

{"; ".join(verdicts)}.

Planned for a camera alone (without --photo-spp; the grid of 128 paths alone, `--refine 0`), the plan recommends {", ".join(cameras)}:
there a camera's photographs are as clean as at the published amount, this benchmark's are
not (their render noise grows with multiple scattering: module docstring).
""" + (f"""
Not re-run this time (`DILUMEN_BENCH_PLAN_MATERIALS`): {", ".join(left_out)}; its last rows are
in this file's git history.
""" if left_out else "")


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None))
