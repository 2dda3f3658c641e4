"""The fit on photographs from an independent renderer, Mitsuba 3 (issue 7).

The project's Monte Carlo renderer computes both the synthetic photographs of
bench_multiple.py and the fit's multiple-scattering correction: an error shared by the
two would cancel there. Here the photographs come from Mitsuba 3 (scalar_rgb, volpath,
``benchmarks/mitsuba_tank.py``: the same tank, bulb and camera), the reference with clear
water, the measurement with a published dilution, each the mean of SEEDS independent
seeds (the same seeds for both, as one camera's pixels see both); their variances from
the seeds' spread. Both go to ``dilumen fit`` as EXRs (``--variance``), once with the
single-scattering model and once with ``--multiple-scattering correct``.

Mitsuba's pixels are heavy-tailed here: the median skewness of a pixel's 512-path seeds
is 0.7 next to the bulb's image and 2.4–3.5 from 5 pixels out (per-path relative std
7–22; volpath has no equiangular sampling, which is the likely cause: the light of a
vertex close to the bulb is found rarely and with a large weight). A mean of few seeds is
then usually below the true mean where the glow is faint, and the fit is a nonlinear
function of the photo: with 8 seeds of 512 paths (stop 21) the single-scattering fit's σs was −5.6 / −8.2 /
−12.9 %, with 32 seeds −13.6 / −14.5 / −19.2 %, against −16.5 / −17.0 / −19.5 % on our
renderer's photograph of the same scene, and the corrected fit +22.7 / +20.4 / +13.1 %
against +2.4 / +11.2 / +3.0 %. So the photographs take 128 seeds (about 45 minutes of
Mitsuba on 2 cores for the pair), and the single fit of the first quarter of them is
reported beside the whole as the measure of what is left: −14.0 / −15.7 / −19.4 %
against −17.8 / −19.6 / −21.4 % with all 128 (stop 27: mitsuba 3.9.1, the box-mean model pixels;
−19.1 / −19.2 / −19.7 % on our renderer's photograph, bench_multiple).

With κ held at 0 in the corrected fit (stop 35, fit.multiple), espresso's corrected σs came
out +0.3 / +1.5 / +0.3 % and σt +0.6 / +1.7 / +0.5 % (stop 36; the three other correction
seeds within −0.3…+0.3 % and +0.2…+1.1 %): 12 of 12 channel-runs within the targets, against
9 of 12 with κ free (σs +1.4 / +4.6 / +2.4 %).

Lowfat milk at its published 16 ml (stop 29; 97–180 % multiple scattering, the regime where
it dominates, fit.multiple) shares the clear water's seeds with espresso (the same scene).
Its 128 seeds took 20 minutes (7–10 s a seed). The single-scattering fit is 41–49 % low in
σs on them, as on our renderer's photograph (43–51 %). The corrected fit (our renderer's
map) gives σs −1.7 / −0.7 / −0.6 % and σt −1.2 / −0.2 / −0.3 %; at correction seed 5021,
σs −0.7 / −1.0 / −0.3 %. So the correction where multiple scattering dominates is not an
error shared by our two renderers. With the late corrections of 32 and 64 batches (stop 41,
fit.multiple.DOMINANT_BATCHES; mitsuba 3.9.1): σs +0.1 / −0.5 / −0.5 %, σt +0.1 / −0.4 / −0.2 %,
g within 0.002 (455 s); at seed 5021 σs −0.2 / −0.8 / −0.0 %, σt −0.2 / −0.6 / +0.3 %. The quarter's single fit of R fell into the channel's
unphysical minimum (σs +73 %, g −1.8): the heavy tail again.

Regular milk at 15 ml (stop 42; 196–300 % multiple scattering, the most of the table's five):
single scattering σs −47.2 / −46.4 / −38.1 %, g −0.20 / −0.27 / −0.41; corrected (dominant regime)
σs −0.3 / −0.0 / −0.8 %, σt −0.3 / +0.2 / −0.8 %, g within 0.002, converged at the fifth
correction (moves 0.89, 1.47, 0.67 std after the second), against −0.2 / +0.5 / −0.1 % on our
renderer's photograph (bench_multiple). Espresso with stop 41's fit: σs −0.0 / +1.0 / −0.4 %
(−0.2 / −0.7 / −0.7 % at seed 5021).

Apple juice at 1799 ml (1–2 % multiple scattering) and shampoo at 240 ml (23–26 %) since stop 47,
so that all five materials of bench_multiple are fitted on Mitsuba's photographs too: corrected σs
+1.9 / −0.6 / +0.5 % and +0.0 / +1.2 / −0.2 %, 12 of 12 channel-runs within the targets (two
correction seeds each), the single-scattering fit −1.1…−4.6 % and −20…−24 % low in σs.

Run: ``python benchmarks/bench_mitsuba_fit.py [WORKDIR]`` (needs ``pip install mitsuba``).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_multiple  # noqa: E402
from dilumen.cli import DOMINANT_BATCHES, DOMINANT_SPP  # noqa: E402
from dilumen.cli import main as dilumen  # noqa: E402
from model import scene_to_toml  # noqa: E402
from model.imageio import write_exr  # noqa: E402
from model.materials import find_material  # noqa: E402
from model.scene import default_scene  # noqa: E402

# (label, material, ml in 23 l, the correction's seeds (`dilumen fit --seed`): the first the
# table's, the others show how far the correction's Monte Carlo noise alone moves σs on the
# same photographs; two for all but regular milk, one there: the milks' corrected fits take
# 5-9 minutes each, and each case's Mitsuba seeds 10-20; bench_multiple's five materials since stop 47)
CASES = [("apple juice", "Apple Juice", 1799.0, (0, 5021)), ("shampoo", "Head & Shoulders Shampoo", 240.0, (0, 5021)),
         ("espresso", "Espresso", 8.0, (0, 5021)), ("regular milk", "Regular Milk", 15.0, (0,)),
         ("lowfat milk", "Lowfat Milk", 16.0, (0, 5021))]
RESOLUTION = (64, 64)
SPP, SEEDS = 512, 128  # Mitsuba paths per pixel per seed, and seeds (module docstring)
SEED0 = 5000
RADIANCE = 1.0e6
MS_SPP = bench_multiple.MS_SPP  # `dilumen fit`'s default


def _seed_stack(scene, medium, folder: Path, name: str) -> tuple[np.ndarray, float]:
    """(SEEDS, H, W, C) Mitsuba images, one per seed, kept in ``folder`` for a rerun, and the
    seconds spent rendering them (0 when kept from an earlier run)."""
    import mitsuba_tank

    # the clear water is one scene and one set of seeds for every case: rendered once, beside the cases
    path = folder.parent / "mitsuba_reference_seeds.npy" if name == "reference" else folder / f"{name}_seeds.npy"
    if path.exists():
        stack = np.load(path)
        if len(stack) == SEEDS:
            return stack, 0.0
    start = time.perf_counter()
    imgs = [mitsuba_tank.render(scene, *medium, RADIANCE, spp=SPP, seed=SEED0 + 17 * s)[0] for s in range(SEEDS)]
    stack = np.stack(imgs)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, stack)
    tmp.replace(path)
    return stack, time.perf_counter() - start


def _write_photo(folder: Path, name: str, stack: np.ndarray, channels) -> None:
    mean = stack.mean(axis=0)
    var = stack.var(axis=0, ddof=1) / len(stack)
    top = mean.max(axis=(0, 1), keepdims=True)
    var = np.maximum(var, (1e-6 * top) ** 2)  # pixels no path reached
    write_exr(folder / f"{name}.exr", mean.astype(np.float32), channels, {})
    write_exr(folder / f"{name}_var.exr", var.astype(np.float32), channels, {})


def _mitsuba_pair(scene, medium, folder: Path) -> float:
    """Render (or reuse) the seeds; write the photographs of all of them and of the first
    quarter (``*_q``). Returns the seconds Mitsuba rendered (0: all kept)."""
    c = medium.n_channels
    seconds = 0.0
    for name, coeffs in {"reference": (np.zeros(c), np.zeros(c), np.zeros(c)),
                         "measurement": (np.asarray(medium.sigma_a), np.asarray(medium.sigma_s),
                                         np.asarray(medium.g))}.items():
        stack, t = _seed_stack(scene, coeffs, folder, name)
        seconds += t
        _write_photo(folder, name, stack, scene.channels)
        _write_photo(folder, name + "_q", stack[: SEEDS // 4], scene.channels)
    return seconds


def _errors(result: dict, truth: dict) -> list[dict]:
    rows = []
    for ch in result["channels"]:
        e, t = result["estimates"][ch], truth[ch]
        corr = result["diagnostics"][ch].get("multiple_scattering_correction") or {}
        rows.append({"channel": ch, "sigma_s": e["sigma_s"]["value"] / t["sigma_s"] - 1,
                     "sigma_s_std": e["sigma_s"]["std"] / t["sigma_s"],
                     "sigma_t": e["sigma_t"]["value"] / t["sigma_t"] - 1,
                     "sigma_t_std": e["sigma_t"]["std"] / t["sigma_t"],
                     "g": e["g"]["value"] - t["g"], "g_std": e["g"]["std"],
                     "ms": result["diagnostics"][ch].get("multiple_scattering_fraction"),
                     "iterations": corr.get("iterations"), "converged": corr.get("converged")})
    return rows


def _fit(folder: Path, setup: Path, mode: str, photos: str, out: str, seed: int = 0) -> tuple[dict, float]:
    done = folder / out / "fit.json"
    if os.environ.get("DILUMEN_BENCH_REUSE") and done.exists():  # with a WORKDIR: report the fits already there
        seconds = folder / f"{out}.seconds"
        return json.loads(done.read_text()), float(seconds.read_text()) if seconds.exists() else float("nan")
    t0 = time.perf_counter()
    rc = dilumen(["fit", str(folder / f"measurement{photos}.exr"), "--variance",
                  str(folder / f"measurement{photos}_var.exr"), "--reference", str(folder / f"reference{photos}.exr"),
                  "--reference-variance", str(folder / f"reference{photos}_var.exr"), "--setup", str(setup),
                  "--multiple-scattering", mode, "--ms-spp", str(MS_SPP), "--seed", str(seed), "--out", str(folder / out)])
    if rc != 0:
        raise RuntimeError(f"dilumen fit exited {rc}")
    seconds = time.perf_counter() - t0
    (folder / f"{out}.seconds").write_text(f"{seconds:.1f}\n")
    return json.loads(done.read_text()), seconds


def _case(work: Path, label: str, material: str, volume: float, seeds: tuple) -> dict:
    folder = work / ("mitsuba_" + label.replace(" ", "_"))
    folder.mkdir(parents=True, exist_ok=True)
    scene = default_scene(resolution=RESOLUTION)
    setup = folder / "setup.toml"
    setup.write_text(scene_to_toml(scene))
    medium = find_material(material).medium(volume, 23000.0)
    t_render = _mitsuba_pair(scene, medium, folder)
    out = {"label": label, "volume": volume, "t_render": t_render, "seeds": seeds}
    truth = {ch: {"sigma_s": float(medium.sigma_s[i]), "sigma_t": float(medium.sigma_t[i]), "g": float(medium.g[i])}
             for i, ch in enumerate(scene.channels)}
    for mode in ("check", "correct"):
        result, out[f"t_{mode}"] = _fit(folder, setup, mode, "", f"fit_{mode}", seed=seeds[0] if mode == "correct" else 0)
        out[mode] = _errors(result, truth)
        if mode == "correct":
            out["dominant"] = any((d.get("multiple_scattering_correction") or {}).get("dominant_multiple_scattering")
                                  for d in result["diagnostics"].values())
    out["check_q"] = _errors(_fit(folder, setup, "check", "_q", "fit_check_q")[0], truth)
    out["reseeded"] = [_errors(_fit(folder, setup, "correct", "", f"fit_correct_{s}", seed=s)[0], truth)
                       for s in seeds[1:]]
    return out


def run(work: Path | None = None) -> str:
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return "## Fits of Mitsuba 3 photographs (issue 7)\n\nMitsuba 3 is not installed: skipped.\n"
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"])  # keep the photographs for a rerun
    # DILUMEN_BENCH_MITSUBA_CASES="lowfat milk": re-run only these labels (comma-separated); the
    # section then says which were left out
    chosen, left_out = bench_multiple.chosen_cases("DILUMEN_BENCH_MITSUBA_CASES", CASES)
    if work is None:
        with tempfile.TemporaryDirectory(prefix="dilumen-mitsuba-") as tmp:
            cases = [_case(Path(tmp), *c) for c in chosen]
    else:
        cases = [_case(work, *c) for c in chosen]
    lines, counts = [], []
    for c in cases:
        within = total = 0
        for i, (ss, co, sq) in enumerate(zip(c["check"], c["correct"], c["check_q"])):
            others = [r[i] for r in c["reseeded"]]
            runs = [co] + others
            within += sum(bench_multiple._meets(r) for r in runs)
            total += len(runs)
            reseeded = " / ".join(f"{r['sigma_s']:+.1%}, {r['sigma_t']:+.1%}" for r in others)
            lines.append(f"| {c['label']} ({c['volume']:g} ml) | {ss['channel']} | "
                         f"{(co['ms'] or 0):.0%} | {ss['sigma_s']:+.1%} / {ss['sigma_t']:+.1%} / {ss['g']:+.3f} | "
                         f"{sq['sigma_s']:+.1%} | "
                         f"{co['sigma_s']:+.1%} ± {co['sigma_s_std']:.1%} / {co['sigma_t']:+.1%} ± "
                         f"{co['sigma_t_std']:.1%} / {co['g']:+.3f} ± {co['g_std']:.3f} | {co['iterations']}"
                         f"{'' if co['converged'] else ' (not converged)'}{' (dominant)' if c['dominant'] else ''} | "
                         f"{reseeded} |")
        counts.append(f"{c['label']} {within} of {total} (seeds {', '.join(str(s) for s in c['seeds'])})")
    times = ", ".join(f"{c['label']}: Mitsuba {c['t_render']:.0f} s"
                      f"{' (its seeds kept from an earlier run)' if c['t_render'] == 0 else ''}, single "
                      f"{c['t_check']:.0f} s, corrected {c['t_correct']:.0f} s" for c in cases)
    return f"""## Fits of Mitsuba 3 photographs (issue 7)

Mitsuba 3 (scalar_rgb, volpath) renders the reference and the measurement
({RESOLUTION[0]}×{RESOLUTION[1]}, {SEEDS} seeds × {SPP} paths per pixel, the same seeds for both,
variance from the seeds' spread); `dilumen fit` with the single-scattering model and with
`--multiple-scattering correct` ({MS_SPP} paths per pixel of our renderer per correction; where
multiple scattering dominates, "(dominant)", {DOMINANT_BATCHES.replace(",", ", ")} batches of {DOMINANT_SPP} paths, fit.multiple).
Errors of σs / σt (relative) / g (absolute); MS the share the correction found; "σs, ¼" the
single-scattering fit's σs on the mean of the first {SEEDS // 4} seeds alone, which shows
how far Mitsuba's heavy-tailed pixels are from converged (module docstring); "other
correction seeds" the corrected σs, σt with the other `--seed`s of the case (the same
photographs: the correction's Monte Carlo noise alone).

| case | ch | MS | single scattering σs / σt / g | σs, ¼ | corrected σs / σt / g | corrections | other correction seeds, σs, σt |
|---|---|---|---|---|---|---|---|
{chr(10).join(lines)}

Channel-runs within 3 % in σs and σt and 0.02 in g: {"; ".join(counts)}.

Times: {times} (Mitsuba: {SEEDS} seeds a case; the first case's time holds the {SEEDS} of the clear
water too, the same scene and seeds for every case).
{f"{chr(10)}Not re-run this time (`DILUMEN_BENCH_MITSUBA_CASES`): {', '.join(left_out)}; their last rows are in this "
  f"file's git history.{chr(10)}" if left_out else ""}"""


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None))
