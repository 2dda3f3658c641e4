"""The fit beyond single scattering at published concentrations (issue 7).

Monte Carlo photographs with all orders of scattering (``dilumen synth``, the project's
path tracer), taken as 16-bit TIFF exposure stacks by the camera simulator, merged by
``dilumen measure``, and fitted twice by ``dilumen fit``: with the single-scattering
model (``--multiple-scattering check``, the default) and with the Monte Carlo correction
(``--multiple-scattering correct``). Published dilutions of Narasimhan et al. (2006),
Table 1, in the default tank at 64×64 pixels, 8192 paths per pixel.

Targets of the corrected fit: σs and σt within 3 %, g within 0.02, at most 5
corrections, under 5 minutes per image on 2 cores.

Run: ``python benchmarks/bench_multiple.py [WORKDIR] [NAME ...]`` (a WORKDIR keeps the
photographs: a second run refits them).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from dilumen.cli import DOMINANT_BATCHES, DOMINANT_SPP, FIT_SPP
from dilumen.cli import main as dilumen
from model import DEFAULT_SETUP_TOML, parse_setup, scene_to_toml

# label, material, ml in 23 l (as published), Monte Carlo paths per pixel of the photo
CASES = [
    ("apple juice", "Apple Juice", 1799.0, 8192),
    ("shampoo", "Head & Shoulders Shampoo", 240.0, 8192),
    ("espresso", "Espresso", 8.0, 8192),
    ("regular milk", "Regular Milk", 15.0, 8192),
    ("lowfat milk", "Lowfat Milk", 16.0, 8192),
]
# The photographs' own Monte Carlo noise must stay below the 3 % it tests: at 96×96 and
# 1024 paths per pixel it was 36–56× the camera's noise and σs's std 3–5 %; 64×64 at
# 8192 paths has 3.6× the paths per channel.
RESOLUTION = (64, 64)
MS_SPP = FIT_SPP  # `dilumen fit`'s default


def _run(cli: list[str]) -> None:
    rc = dilumen(cli)
    if rc != 0:
        raise RuntimeError(f"dilumen {' '.join(cli)} exited {rc}")


def _errors(result: dict, truth: dict) -> list[dict]:
    rows = []
    for ch in result["channels"]:
        est, true = result["estimates"][ch], truth["tank"][ch]
        rows.append({"channel": ch, "ms": truth["render"]["glow"][ch]["multiple_scattering_fraction"],
                     "sigma_s": est["sigma_s"]["value"] / true["sigma_s"] - 1,
                     "sigma_s_std": est["sigma_s"]["std"] / true["sigma_s"],
                     "sigma_t": est["sigma_t"]["value"] / true["sigma_t"] - 1,
                     "sigma_t_std": est["sigma_t"]["std"] / true["sigma_t"],
                     "g": est["g"]["value"] - true["g"], "g_std": est["g"]["std"],
                     "correction": result["diagnostics"][ch].get("multiple_scattering_correction")})
    return rows


def _case(work: Path, label: str, material: str, volume: float, spp: int, seed: int, reuse_fits: bool = False,
          modes: tuple[str, ...] = ("check", "correct"), resolution: tuple[int, int] = RESOLUTION,
          ms_spp: int = MS_SPP) -> dict:
    """Render, measure and fit one case; ``modes`` are ``dilumen fit --multiple-scattering``
    values, "correct:W" the corrected fit on a correction image W pixels across (``--ms-size``),
    "correct:W:N" with N paths per pixel per correction instead of ``ms_spp``."""
    folder = work / label.replace(" ", "_")
    folder.mkdir(parents=True, exist_ok=True)  # bench_large puts its case one level down
    setup = folder / "setup.toml"
    data = tomllib.loads(DEFAULT_SETUP_TOML)
    data["camera"]["resolution"] = list(resolution)
    setup.write_text(scene_to_toml(parse_setup(data, "benchmark setup")))
    t0 = time.perf_counter()
    if not (folder / "measurement.bundle").exists():
        _run(["synth", "--setup", str(setup), "--material", material, "--volume-ml", str(volume), "--spp", str(spp),
              "--stack", "tiff", "--seed", str(seed), "--out", str(folder / "synth")])
        for name in ("reference", "measurement"):
            _run(["measure", str(folder / "synth" / name), "--out", str(folder / f"{name}.bundle")])
    t_synth = time.perf_counter() - t0
    truth = json.loads((folder / "synth" / "truth.json").read_text())
    # the paths the photographs were rendered with (a reused folder's may differ from ``spp``)
    out = {"label": label, "material": material, "volume": volume, "spp": truth["render"]["spp"], "t_synth": t_synth}
    for mode in modes:
        t0 = time.perf_counter()
        name = mode.replace(":", "_")
        how, size, spp_here = (mode.split(":") + ["", ""])[:3]
        done = reuse_fits and (folder / f"fit_{name}" / "fit.json").exists()
        _run(["fit", str(folder / "measurement.bundle"), "--reference", str(folder / "reference.bundle"), "--setup",
              str(setup), "--volume-ml", str(volume), "--seed", str(seed), "--multiple-scattering", how,
              "--ms-spp", spp_here or str(ms_spp), *(["--ms-size", size] if size else []),
              "--out", str(folder / f"fit_{name}")]) if not done else None
        result = json.loads((folder / f"fit_{name}" / "fit.json").read_text())
        timing = folder / f"fit_{name}.seconds"
        if not done:
            timing.write_text(f"{time.perf_counter() - t0:.1f}\n")
        out[f"t_{mode}"] = float(timing.read_text()) if timing.exists() else float("nan")
        out[mode] = _errors(result, truth)
        out[f"warnings_{mode}"] = result.get("warnings", [])
    return out


def chosen_cases(variable: str, cases: list) -> tuple[list, list]:
    """The ``cases`` (tuples, named by their first item) that the environment variable
    ``variable`` names, comma-separated (unset or empty: all), and the names of the others,
    so that a benchmark's section can say which it left out; none of them named: SystemExit."""
    only = [m.strip() for m in os.environ.get(variable, "").split(",") if m.strip()]
    chosen = [c for c in cases if not only or c[0] in only]
    if not chosen:
        raise SystemExit(f"{variable}: none of {only} is one of {[c[0] for c in cases]}")
    return chosen, [c[0] for c in cases if c not in chosen]


def _meets(r: dict) -> bool:
    corr = r.get("correction")
    converged = corr is None or (bool(corr.get("converged")) and corr.get("converged_at", 0) <= 5)
    return abs(r["sigma_s"]) <= 0.03 and abs(r["sigma_t"]) <= 0.03 and abs(r["g"]) <= 0.02 and converged


def _pinned(r: dict) -> bool:
    """Whether the reported stds of σs and σt both lie within the 3 % targets themselves."""
    return r["sigma_s_std"] <= 0.03 and r["sigma_t_std"] <= 0.03


def _text(cases: list[dict], resolution: tuple[int, int] = RESOLUTION) -> str:
    lines = []
    for c in cases:
        for ss, co in zip(c["check"], c["correct"]):
            corr = co["correction"] or {}
            at = corr.get("converged_at")
            its = (f"{corr.get('iterations', '–')}"
                   f"{' (not converged)' if not corr.get('converged') else ''}"
                   f"{f' (converged at {at})' if corr.get('converged') and at is not None else ''}"
                   f"{' (dominant)' if corr.get('dominant_multiple_scattering') else ''}")
            lines.append(
                f"| {c['label']} ({c['volume']:g} ml) | {ss['channel']} | {ss['ms']:.0%} | "
                f"{ss['sigma_s']:+.1%} / {ss['sigma_t']:+.1%} / {ss['g']:+.3f} | "
                f"{co['sigma_s']:+.1%} ± {co['sigma_s_std']:.1%} / {co['sigma_t']:+.1%} ± {co['sigma_t_std']:.1%} / "
                f"{co['g']:+.3f} ± {co['g_std']:.3f} | {its} | {'yes' if _meets(co) else '**no**'} |")
    n_ok = sum(_meets(r) for c in cases for r in c["correct"])
    # A channel within the targets whose reported std of σs or σt exceeds them is inside by
    # chance, not measured to 3 %: counted apart.
    n_pinned = sum(_meets(r) and _pinned(r) for c in cases for r in c["correct"])
    n = sum(len(c["correct"]) for c in cases)
    # calibration: how often the truth lies in the reported 90 % interval (±1.645 std)
    covered = {k: sum(abs(r[k]) <= 1.645 * r[f"{k}_std"] for c in cases for r in c["correct"])
               for k in ("sigma_s", "sigma_t", "g")}
    gains = [(r["correction"] or {}).get("fixed_point_gain") for c in cases for r in c["correct"]]
    gains = [x for x in gains if x is not None]
    gain_text = (f" The iteration's gain (largest |eigenvalue| of ∂F/∂q₀, `fixed_point_gain`) is "
                 f"{min(gains):.2f}–{max(gains):.2f}; the stds are the fixed point's." if gains else "")
    def secs(t):
        return "–" if t != t else f"{t:.0f} s"

    times = ", ".join(f"{c['label']}: single {secs(c['t_check'])}, corrected {secs(c['t_correct'])}" for c in cases)
    spps = sorted({c["spp"] for c in cases})
    spp_text = "–".join(f"{x}" for x in (spps[0], spps[-1])) if len(spps) > 1 else f"{spps[0]}"
    title = "" if resolution == RESOLUTION else f", {resolution[0]}×{resolution[1]} pixels"
    return f"""## Beyond single scattering: published concentrations{title} (issue 7)

`dilumen synth` (all orders, {spp_text} paths per pixel, 16-bit TIFF stacks from the camera
simulator) → `dilumen measure` → `dilumen fit --multiple-scattering check` (the
single-scattering fit) and `--multiple-scattering correct` ({MS_SPP} Monte Carlo paths per
pixel per correction in 8 seeds, averaged over the tank's 8 mirror symmetries; the
corrections within 4 std of the latest estimate pooled; κ, the glow's own extinction, held at
0 since stop 35, "κ in the corrected fit"). Where `dilumen fit`'s quick look finds
multiple scattering above 50 % of the glow ("dominant": the milks), the corrections are
{DOMINANT_BATCHES.replace(",", ", ")} batches of {DOMINANT_SPP} paths instead until the iteration has converged, then one
with the batches that complete the map's pool to the schedule's last two together (since stop 48,
`fit.multiple.completing_pool`), with the excess's slopes from the derivative tallies
(rendered in 4 batches of each correction, `fit.multiple.DOMINANT_TALLY_BATCHES`)
and σa ≥ 0 (`fit.multiple.dominant_settings`). Default tank, {resolution[0]}×{resolution[1]} pixels, the published
dilutions. Errors of σs / σt (relative) / g (absolute), ± the reported std (data and the
correction's Monte Carlo noise — its linear response, scaled once a map pools corrections by
the factor a delete-a-group jackknife of the fit finds, `fit.multiple.jackknife_inflation` —
carried to the iteration's fixed point); MS the share multiple scattering adds to the
single-scattered glow in the truth's render. Corrections: how many were rendered, and the
first whose move lay within the Monte Carlo noise of the pooled map's change (or below a
tenth of a std): converged there, the iteration goes on only while the map's noise is more
than half of the std of σs or σt (`fit.multiple.MC_STOP_SHARE`). Targets of the corrected fit: σs and
σt within 3 %, g within 0.02, converged within 5 corrections ("meets" checks these),
< 5 minutes (Times).

| case | ch | MS | single scattering σs / σt / g | corrected σs / σt / g | corrections | meets |
|---|---|---|---|---|---|---|
{chr(10).join(lines)}

{n_ok} of {n} channels meet the targets, {n_pinned} of them with a reported std of σs and σt
within 3 % (the others lie within the targets by chance: their std is larger). The truth lies within ±1.645 reported std (the 90 %
interval) in {covered["sigma_s"]} of {n} channels for σs, {covered["sigma_t"]} for σt and {covered["g"]} for g.{gain_text}
Times: {times}.
"""


def run(work: Path | None = None, names: list[str] | None = None, seed: int = 21,
        resolution: tuple[int, int] = RESOLUTION) -> str:
    cases = [c for c in CASES if not names or c[0] in names]
    reuse = bool(os.environ.get("DILUMEN_BENCH_REUSE"))  # with a WORKDIR: report the fits already there
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"])  # keep the photographs for a rerun
    # Each case its own seeds, whichever subset runs, 100 apart: the correction's 8 batches
    # take seed + 0…7, and cases one apart shared 7 of them (correlated errors).
    if work is None:
        with tempfile.TemporaryDirectory(prefix="dilumen-multiple-") as tmp:
            return _text([_case(Path(tmp), *c, seed=seed + 100 * CASES.index(c), resolution=resolution)
                          for c in cases], resolution)
    work.mkdir(parents=True, exist_ok=True)
    return _text([_case(work, *c, seed=seed + 100 * CASES.index(c), reuse_fits=reuse, resolution=resolution)
                  for c in cases], resolution)


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None, sys.argv[2:] or None))
