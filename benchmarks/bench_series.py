"""Dilution series with all orders of scattering (issue 6): `dilumen series` on Monte
Carlo photographs of lowfat milk at five amounts in the default tank (96×96, HDR with the
Monte Carlo variance), each fitted by `dilumen fit` with its multiple-scattering check.
Says how far each member's single-scattering estimate is from the truth, where the
series stops scaling, and how close the joint natural coefficients come."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from data_synthetic.synth import SynthOptions, synthesize
from dilumen.cli import main as cli
from model import scene_to_toml
from model.materials import find_material
from model.scene import DEFAULT_SETUP_TOML, parse_setup

VOLUMES = [0.1, 0.3, 1.0, 3.0, 10.0]


def run() -> str:
    import tomllib

    data = tomllib.loads(DEFAULT_SETUP_TOML)
    data["camera"]["resolution"] = [96, 96]
    scene = parse_setup(data, "bench")
    mat = find_material("Lowfat Milk")
    rows, fits = [], []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "setup.toml").write_text(scene_to_toml(scene))
        for i, v in enumerate(VOLUMES):
            folder = tmp / f"synth{i}"
            truth = synthesize(folder, scene, mat.medium(v), 1e6, SynthOptions(spp=64, seed=10 + i, stack="none",
                                                                            progress=False))
            out = tmp / f"fit{i}"
            rc = cli(["fit", str(folder / "measurement"), "--reference", str(folder / "reference"), "--setup",
                      str(tmp / "setup.toml"), "--out", str(out), "--volume-ml", str(v), "--seed", str(i)])
            assert rc == 0
            fit = json.loads((out / "fit.json").read_text())
            fits.append(str(out))
            ms_true = [truth["render"]["glow"][ch]["multiple_scattering_fraction"] for ch in scene.channels]
            nat = fit["natural"]
            err_s = [nat[ch]["sigma_s"]["value"] / mat.sigma_s[c] - 1 for c, ch in enumerate(scene.channels)]
            err_g = [nat[ch]["g"]["value"] - mat.g[c] for c, ch in enumerate(scene.channels)]
            ms_fit = [fit["diagnostics"][ch]["multiple_scattering_fraction"] for ch in scene.channels]
            rows.append(f"| {v:g} | {'/'.join(f'{100 * x:.1f}' for x in ms_true)} | "
                        f"{'/'.join(f'{100 * x:.1f}' for x in ms_fit)} | "
                        f"{'/'.join(f'{100 * x:+.1f}' for x in err_s)} | {'/'.join(f'{x:+.4f}' for x in err_g)} |")
        rc = cli(["series", *fits, "--out", str(tmp / "series")])
        assert rc == 0
        res = json.loads((tmp / "series" / "series.json").read_text())
    seconds = time.perf_counter() - start
    lin = res["linearity"]
    summary = []
    for c, ch in enumerate(scene.channels):
        n = res["natural"][ch]
        e_s = n["sigma_s"]["value"] / mat.sigma_s[c] - 1
        z_s = (n["sigma_s"]["value"] - mat.sigma_s[c]) / n["sigma_s"]["std"]
        e_g = n["g"]["value"] - mat.g[c]
        brk = lin[ch]["first_failing_fraction"]
        summary.append(f"| {ch} | {lin[ch]['members_used']} of {len(VOLUMES)} | "
                       f"{'none' if brk is None else f'{brk * 23000:g} ml'} | {100 * e_s:+.2f} % ({z_s:+.1f} σ) | "
                       f"{e_g:+.4f} ± {n['g']['std']:.4f} |")
    return f"""## Dilution series with all orders of scattering (issue 6)

Lowfat milk at {', '.join(f'{v:g}' for v in VOLUMES)} ml in 23 l, Monte Carlo photographs with
all orders of scattering (96×96, 64 paths per pixel, HDR with its variance), each fitted
with single scattering (`dilumen fit`, multiple-scattering check on), then `dilumen series`.
Multiple-scattering share of the glow: the truth from the renderer and the fit's quick check;
errors of each member's natural estimate (R/G/B):

| ml | MS share, truth (%) | MS share, fit's check (%) | σs,nat error (%) | g error |
|---|---|---|---|---|
{chr(10).join(rows)}

`dilumen series` (members from the most dilute up, until one disagrees with the ones below
it at p < 0.001 or its check measures more than 5 % of multiple scattering):

| channel | members used | first failing | natural σs error | g error ± std |
|---|---|---|---|---|
{chr(10).join(summary)}

{len(res['warnings'])} warnings. {seconds:.0f} s in all.
"""
