"""Accuracy of the fit without the inverse crime (issue 5).

Monte Carlo photographs with all orders of scattering (``dilumen synth``: the project's
independent path tracer, not the fit's model), taken as 16-bit exposure stacks by the
camera simulator (shot, read and quantisation noise, vignetting, glare), merged by
``dilumen measure`` and fitted by ``dilumen fit`` — the commands a user runs. Three
published materials at dilutions where multiple scattering adds at most ~2 % of the
glow: a milk (weakly absorbing, g ≈ 0.9), a coffee (absorption comparable to
scattering) and a juice (absorption 5–15× scattering, g ≈ 0.95), the juice seen by an
oblique camera with an off-centre bulb.

Targets: σs within 2 % and g within 0.01; σt within 2 % where the data pin it (its
std below 1 %), otherwise within its 90 % interval; σa within its 90 % interval.
"""

from __future__ import annotations

import json
import tempfile
import time
import tomllib
from pathlib import Path


from dilumen.cli import main as dilumen
from model import DEFAULT_SETUP_TOML, parse_setup, scene_to_toml

OBLIQUE = {"camera": {"position": [450.0, 250.0, 1300.0], "look_at": [40.0, -30.0, -100.0]},
           "source": {"position": [40.0, -30.0, -100.0], "radius": 4.0}}
# name, material, ml in 23 l, resolution, geometry overrides, Monte Carlo paths per pixel.
# The paths per pixel keep the renderer's own noise (which a camera does not have, and
# which dominates the residuals: reduced χ² with the camera's variances 30-300) below what
# the 2 % target needs; the juice, absorbing 5-15x more than it scatters, glows least.
CASES = [
    ("milk", "Lowfat Milk", 0.25, (128, 128), {}, 1024),
    ("coffee", "Espresso", 0.45, (128, 128), {}, 512),
    ("juice, oblique", "Apple Juice", 1300.0, (128, 112), OBLIQUE, 4096),
]


def _scene(resolution, overrides):
    data = tomllib.loads(DEFAULT_SETUP_TOML)
    data["camera"]["resolution"] = list(resolution)
    for section, values in overrides.items():
        data[section].update(values)
    return parse_setup(data, "benchmark setup")


def _run(cli: list[str]) -> None:
    rc = dilumen(cli)
    if rc != 0:
        raise RuntimeError(f"dilumen {' '.join(cli)} exited {rc}")


def _case(work: Path, label, material, volume, resolution, overrides, spp, seed) -> dict:
    folder = work / label.split(",")[0]
    folder.mkdir()
    setup = folder / "setup.toml"
    setup.write_text(scene_to_toml(_scene(resolution, overrides)))
    t0 = time.perf_counter()
    _run(["synth", "--setup", str(setup), "--material", material, "--volume-ml", str(volume), "--spp", str(spp),
          "--stack", "tiff", "--seed", str(seed), "--out", str(folder / "synth")])
    t_synth = time.perf_counter() - t0
    for name in ("reference", "measurement"):
        _run(["measure", str(folder / "synth" / name), "--out", str(folder / f"{name}.bundle")])
    t0 = time.perf_counter()
    _run(["fit", str(folder / "measurement.bundle"), "--reference", str(folder / "reference.bundle"), "--setup",
          str(setup), "--volume-ml", str(volume), "--seed", str(seed), "--out", str(folder / "fit")])
    t_fit = time.perf_counter() - t0
    truth = json.loads((folder / "synth" / "truth.json").read_text())
    result = json.loads((folder / "fit" / "fit.json").read_text())
    rows = []
    for ch in result["channels"]:
        est, true = result["estimates"][ch], truth["tank"][ch]
        ms = truth["render"]["glow"][ch]["multiple_scattering_fraction"]
        ms_fit = result["diagnostics"][ch].get("multiple_scattering_fraction")
        ss, st, sa, g = (est[k] for k in ("sigma_s", "sigma_t", "sigma_a", "g"))
        pinned = st["std"] < 0.01 * st["value"]
        row = dict(channel=ch, ms=ms, ms_fit=ms_fit,
                   sigma_s=ss["value"] / true["sigma_s"] - 1, sigma_s_std=ss["std"] / true["sigma_s"],
                   g=g["value"] - true["g"], g_std=g["std"],
                   sigma_t=st["value"] / true["sigma_t"] - 1, sigma_t_std=st["std"] / true["sigma_t"],
                   sigma_t_in=st["ci90"][0] <= true["sigma_t"] <= st["ci90"][1], pinned=pinned,
                   sigma_a=sa["value"], sigma_a_true=true["sigma_a"], sigma_a_ci=sa["ci90"],
                   sigma_a_in=sa["ci90"][0] <= true["sigma_a"] <= sa["ci90"][1],
                   chi2=result["diagnostics"][ch].get("chi2_reduced"))
        row["ok"] = (abs(row["sigma_s"]) <= 0.02 and abs(row["g"]) <= 0.01 and row["sigma_a_in"]
                     and ((pinned and abs(row["sigma_t"]) <= 0.02) or (not pinned and row["sigma_t_in"])))
        rows.append(row)
    return dict(label=label, material=material, volume=volume, resolution=resolution, rows=rows, spp=spp,
                t_synth=t_synth, t_fit=t_fit, warnings=result.get("warnings", []))


def run(seed: int = 11) -> str:
    with tempfile.TemporaryDirectory(prefix="dilumen-accuracy-") as tmp:
        cases = [_case(Path(tmp), *case, seed=seed + i) for i, case in enumerate(CASES)]
    lines = []
    for case in cases:
        for r in case["rows"]:
            ms_fit = f"{r['ms_fit']:.1%}" if r["ms_fit"] is not None else "–"
            lines.append(
                f"| {case['label']} ({case['volume']:g} ml) | {r['channel']} | {r['ms']:.1%} / {ms_fit} | "
                f"{r['sigma_s']:+.2%} ± {r['sigma_s_std']:.2%} | {r['g']:+.4f} ± {r['g_std']:.4f} | "
                f"{r['sigma_t']:+.2%} ± {r['sigma_t_std']:.2%} {'(pinned)' if r['pinned'] else ''}"
                f"{'' if r['sigma_t_in'] else ' **outside 90 %**'} | "
                f"{r['sigma_a']:.3g} [{r['sigma_a_ci'][0]:.3g}, {r['sigma_a_ci'][1]:.3g}] vs {r['sigma_a_true']:.3g}"
                f"{'' if r['sigma_a_in'] else ' **outside**'} | {r['chi2']:.2f} | {'yes' if r['ok'] else '**no**'} |")
    n_ok = sum(r["ok"] for c in cases for r in c["rows"])
    n = sum(len(c["rows"]) for c in cases)
    times = ", ".join(f"{c['label']}: synth {c['t_synth']:.0f} s, fit {c['t_fit']:.0f} s" for c in cases)
    warnings = "\n".join(f"- {c['label']}: {w}" for c in cases for w in c["warnings"]) or "- none"
    return f"""## Fit accuracy on Monte Carlo photographs (issue 5)

`dilumen synth` (all orders, {', '.join(str(c['spp']) for c in cases)} paths per pixel, 16-bit TIFF exposure stacks from the camera
simulator) → `dilumen measure` → `dilumen fit` (defaults: 1 % model-error floor, the
multiple-scattering check on). Default tank; the juice seen by an oblique camera
(from [450, 250, 1300] mm) with the bulb off centre at [40, −30, −100] mm, radius 4 mm.
Errors relative to the truth (σs, σt), absolute for g, ± the fit's own standard deviation.
MS: the share of the glow that multiple scattering adds, in the truth's render / as the
fit's own check estimates it. σt is "pinned" where its std is below 1 %.
Targets: σs within 2 %, g within 0.01, σt within 2 % where pinned and within its 90 %
interval otherwise, σa within its 90 % interval.

| case | ch | MS truth / fit | σs | g | σt | σa [90 %] vs truth | χ²red | meets |
|---|---|---|---|---|---|---|---|---|
{chr(10).join(lines)}

{n_ok} of {n} channels meet every target. Times: {times}.

Warnings of the fits:
{warnings}
"""


if __name__ == "__main__":
    print(run())
