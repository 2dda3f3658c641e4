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
variances is 41–46. Espresso (stop 29): the plan gives 18.5 ml (58–64 % multiple
scattering, the dominant regime; published 8 ml at 22–25 %), where the corrected fit came
out within 2.3 % in σs and 0.9 % in σt (265 s), against 1.6 % and 1.4 % at 8 ml. Its first
corrected fit, before a correction's own share could switch the regime (fit.multiple), had
given σs 8–23 % high: this check found that.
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

# (material, bench_multiple's label and seed of its published dilution, the planned case's
# folder prefix, the plan's JSON): bench_multiple's photographs and fits of the published
# dilutions are reused when they are there
CASES = [("Lowfat Milk", "lowfat milk", 25, "planned milk", "plan.json"),
         ("Espresso", "espresso", 221, "planned espresso", "plan_espresso.json")]
NAMES = {"sigma_s": "σs", "sigma_t": "σt", "g": "g"}


def _worst(rows: list[dict]) -> dict:
    return {k: max(abs(r[k]) for r in rows) for k in NAMES}


def _fmt(w: dict, key: str | None = None) -> str:
    if key is not None:
        return f"{w[key]:.3f}" if key == "g" else f"{w[key]:.1%}"
    return f"{w['sigma_s']:.1%} / {w['sigma_t']:.1%} / {w['g']:.3f}"


def _material(work: Path, setup: Path, material: str, label: str, seed: int, prefix: str, plan_name: str,
              reuse: bool) -> dict:
    plan_path = work / plan_name
    if not (reuse and plan_path.exists()):
        if dilumen(["plan", "--setup", str(setup), "--material", material, "--out", str(plan_path)]) != 0:
            raise RuntimeError("dilumen plan failed")
    plan = json.loads(plan_path.read_text())
    best = plan["recommended"]
    volume = round(best["volume_ml"], 3)
    published_ml, spp = next((ml, n) for lab, mat, ml, n in bench_multiple.CASES if mat == material)
    # the amount in the folder's name: a work folder reused after the plan changed must not
    # hand the photos of another amount to this one
    planned = bench_multiple._case(work, f"{prefix} {volume:g} ml", material, volume, spp, seed=41, reuse_fits=reuse)
    published = bench_multiple._case(work, label, material, published_ml, spp, seed=seed, reuse_fits=True)
    return {"material": material, "plan": plan, "volume": volume, "published_ml": published_ml, "spp": spp,
            "planned": planned, "published": published}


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
    cases = [_material(work, setup, *c, reuse=reuse) for c in CASES]
    if tmp is not None:
        tmp.cleanup()
    rows, verdicts = [], []
    for c in cases:
        plan, best = c["plan"], c["plan"]["recommended"]
        exp = best["channels"]
        w = {"plan single": _worst(c["planned"]["check"]), "plan corrected": _worst(c["planned"]["correct"]),
             "published single": _worst(c["published"]["check"]),
             "published corrected": _worst(c["published"]["correct"])}
        w_plan = w["plan corrected"] if plan["fit"] == "corrected" else w["plan single"]
        w_best = {k: min(w["published single"][k], w["published corrected"][k]) for k in NAMES}
        better = [NAMES[k] for k in NAMES if w_plan[k] <= w_best[k]]
        worse = [f"{NAMES[k]} ({_fmt(w_plan, k)} against {_fmt(w_best, k)})" for k in NAMES if NAMES[k] not in better]
        ms = max(v["multiple_scattering_fraction"] for v in exp.values())
        rows.append(f"| {c['material']} | {c['volume']:g} ml (plan: expected std "
                    f"{100 * max(v['std_sigma_s_relative'] for v in exp.values()):.2f} / "
                    f"{100 * max(v['std_sigma_t_relative'] for v in exp.values()):.2f} %, MS {ms:.0%}, "
                    f"{best['frames']} frames) | {_fmt(w['plan single'])} | {_fmt(w['plan corrected'])} | "
                    f"{c['published_ml']:g} ml | {_fmt(w['published single'])} | {_fmt(w['published corrected'])} |")
        verdicts.append(f"{c['material']}: at least as accurate in {' and '.join(better) or 'nothing'}"
                        + (f"; **not** in {', '.join(worse)}" if worse else ""))
    return f"""## `dilumen plan` against the published dilution (issue 7)

`dilumen plan --material M` (planned for the {cases[0]['plan']['fit']} fit) on the default tank at
{bench_multiple.RESOLUTION[0]}×{bench_multiple.RESOLUTION[1]}; the recommended and the published amounts rendered with all
orders ({cases[0]['spp']} paths per pixel), taken by the camera simulator, merged and fitted by `dilumen fit`
with the single-scattering model and with the correction. Worst channel's |error| of σs / σt / g:

| material | recommended | single | corrected | published | single | corrected |
|---|---|---|---|---|---|---|
{chr(10).join(rows)}

The recommendation, fitted as it was planned for, against the published dilution's better fit:
{"; ".join(verdicts)}.
"""


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None))
