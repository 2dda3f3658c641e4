"""Dilution series with all orders of scattering (issues 6 and 7): `dilumen series` on Monte
Carlo photographs of lowfat milk at six amounts in the default tank (64×64, 8192 paths per
pixel, as bench_multiple's, HDR with the Monte Carlo variance), up to the published 16 ml in 23 l.
At 96×96 and 64 paths per pixel (stop 38's first run) the photographs' own render noise, which
grows with multiple scattering, decided the strong members: corrected σs came out −9…+36 %
at 3 ml and +54 % (R) at 16 ml, and the corrected series stopped at 3 ml as the single one did.

With DILUMEN_BENCH_WORK the photographs are kept there and reused (the fits are run again;
with DILUMEN_BENCH_REUSE=1 too, the fits as well).

Each photograph is fitted twice by `dilumen fit`: with single scattering and its
multiple-scattering check (issue 6), and with `--multiple-scattering correct` (issue 7).
Says how far each member's estimate is from the truth, where each series stops scaling,
and how close its joint natural coefficients come: the corrected series should keep the
members the single-scattering one must drop (multiple scattering above 5 %, or members
that disagree with the more dilute ones at p < 0.001), and so end with a smaller std."""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from data_synthetic.synth import SynthOptions, synthesize
from dilumen.cli import main as cli
from model import scene_to_toml
from model.materials import find_material
from model.scene import DEFAULT_SETUP_TOML, parse_setup

VOLUMES = [0.1, 0.3, 1.0, 3.0, 10.0, 16.0]
RESOLUTION = 64
SPP = 8192


def _member_row(v: float, fit: dict, ms_true: list, mat, channels) -> str:
    nat = fit["natural"]
    err_s = [nat[ch]["sigma_s"]["value"] / mat.sigma_s[c] - 1 for c, ch in enumerate(channels)]
    err_g = [nat[ch]["g"]["value"] - mat.g[c] for c, ch in enumerate(channels)]
    ms_fit = [fit["diagnostics"][ch]["multiple_scattering_fraction"] for ch in channels]
    return (f"| {v:g} | {'/'.join(f'{100 * x:.1f}' for x in ms_true)} | "
            f"{'/'.join(f'{100 * x:.1f}' for x in ms_fit)} | "
            f"{'/'.join(f'{100 * x:+.1f}' for x in err_s)} | {'/'.join(f'{x:+.4f}' for x in err_g)} |")


def _series_rows(res: dict, mat, channels) -> list:
    lin, rows = res["linearity"], []
    for c, ch in enumerate(channels):
        n = res["natural"][ch]
        e_s = n["sigma_s"]["value"] / mat.sigma_s[c] - 1
        z_s = (n["sigma_s"]["value"] - mat.sigma_s[c]) / n["sigma_s"]["std"]
        e_g = n["g"]["value"] - mat.g[c]
        brk = lin[ch]["first_failing_fraction"]
        rows.append(f"| {ch} | {lin[ch]['members_used']} of {len(VOLUMES)} | "
                    f"{'none' if brk is None else f'{brk * 23000:g} ml'} | {100 * e_s:+.2f} % ({z_s:+.1f} σ) | "
                    f"{100 * n['sigma_s']['std'] / mat.sigma_s[c]:.2f} % | {e_g:+.4f} ± {n['g']['std']:.4f} |")
    return rows


def run() -> str:
    import tomllib

    data = tomllib.loads(DEFAULT_SETUP_TOML)
    data["camera"]["resolution"] = [RESOLUTION, RESOLUTION]
    scene = parse_setup(data, "bench")
    channels = scene.channels
    mat = find_material("Lowfat Milk")
    rows, rows_c, fits, fits_c, notes = [], [], [], [], []
    start = time.perf_counter()
    keep = os.environ.get("DILUMEN_BENCH_WORK")
    reuse = bool(os.environ.get("DILUMEN_BENCH_REUSE"))
    with tempfile.TemporaryDirectory() as scratch:
        tmp = Path(keep) / "series" if keep else Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        (tmp / "setup.toml").write_text(scene_to_toml(scene))
        for i, v in enumerate(VOLUMES):
            folder = tmp / f"synth{i}"
            if (folder / "truth.json").exists() and keep:
                truth = json.loads((folder / "truth.json").read_text())
            else:
                truth = synthesize(folder, scene, mat.medium(v), 1e6,
                                   SynthOptions(spp=SPP, seed=10 + i, stack="none", progress=False))
            ms_true = [truth["render"]["glow"][ch]["multiple_scattering_fraction"] for ch in channels]
            base = ["fit", str(folder / "measurement"), "--reference", str(folder / "reference"), "--setup",
                    str(tmp / "setup.toml"), "--volume-ml", str(v), "--seed", str(i)]
            for mode, out, into, table in (("check", tmp / f"fit{i}", fits, rows),
                                           ("correct", tmp / f"fitc{i}", fits_c, rows_c)):
                if not (reuse and (out / "fit.json").exists()):
                    assert cli([*base, "--multiple-scattering", mode, "--out", str(out)]) == 0
                fit = json.loads((out / "fit.json").read_text())
                into.append(str(out))
                table.append(_member_row(v, fit, ms_true, mat, channels))
                if mode == "correct":
                    corr = [fit["diagnostics"][ch]["multiple_scattering_correction"] for ch in channels]
                    notes.append(f"{v:g} ml " + "/".join(
                        (f"{c['converged_at']}" if c["converged"] else "not") + ("d" if c["dominant_multiple_scattering"]
                                                                                 else "") for c in corr))
        results = []
        for name, members in (("series", fits), ("series_corrected", fits_c)):
            assert cli(["series", *members, "--out", str(tmp / name)]) == 0
            results.append(json.loads((tmp / name / "series.json").read_text()))
    seconds = time.perf_counter() - start
    res, res_c = results
    gain = "/".join(f"{res['natural'][ch]['sigma_s']['std'] / res_c['natural'][ch]['sigma_s']['std']:.1f}"
                    for ch in channels)
    return f"""## Dilution series with all orders of scattering (issues 6 and 7)

Lowfat milk at {', '.join(f'{v:g}' for v in VOLUMES)} ml in 23 l (16 ml: the published
dilution), Monte Carlo photographs with all orders of scattering ({RESOLUTION}×{RESOLUTION}, {SPP} paths per pixel,
HDR with its variance), each fitted with single scattering (`dilumen fit`, multiple-scattering
check on) and with `dilumen fit --multiple-scattering correct`, then `dilumen series` on
each set. Multiple-scattering share of the glow: the truth from the renderer and the fit's
quick check (for the corrected fits, the share in its converged correction); errors of each
member's natural estimate (R/G/B).

Single scattering:

| ml | MS share, truth (%) | MS share, fit's check (%) | σs,nat error (%) | g error |
|---|---|---|---|---|
{chr(10).join(rows)}

Corrected (`--multiple-scattering correct`; converged at correction R/G/B, "d" where the fit took
the dominant regime: {', '.join(notes)}):

| ml | MS share, truth (%) | MS share, the fit's (%) | σs,nat error (%) | g error |
|---|---|---|---|---|
{chr(10).join(rows_c)}

`dilumen series` (members from the most dilute up, until one disagrees with the ones below
it at p < 0.001, or its check measures more than 5 % of multiple scattering and it was not
corrected):

| channel | members used | first failing | natural σs error | its std | g error ± std |
|---|---|---|---|---|---|
{chr(10).join(_series_rows(res, mat, channels))}

The same with the corrected fits:

| channel | members used | first failing | natural σs error | its std | g error ± std |
|---|---|---|---|---|---|
{chr(10).join(_series_rows(res_c, mat, channels))}

The corrected series' std of natural σs is {gain}× smaller (R/G/B). Warnings: {len(res['warnings'])} single,
{len(res_c['warnings'])} corrected. {seconds:.0f} s in all.
"""
