"""The fit on photographs from an independent renderer, Mitsuba 3 (issue 7).

The project's Monte Carlo renderer computes both the synthetic photographs of
bench_multiple.py and the fit's multiple-scattering correction: an error shared by the
two would cancel there. Here the photographs come from Mitsuba 3 (scalar_rgb, volpath,
``benchmarks/mitsuba_tank.py``: the same tank, bulb and camera), the reference with clear
water, the measurement with a published dilution; their variances from the spread of
independent seeds. Both go to ``dilumen fit`` as EXRs (``--variance``), once with the
single-scattering model and once with ``--multiple-scattering correct``.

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

from dilumen.cli import main as dilumen  # noqa: E402
from model import scene_to_toml  # noqa: E402
from model.imageio import write_exr  # noqa: E402
from model.materials import find_material  # noqa: E402
from model.scene import default_scene  # noqa: E402

CASES = [("espresso", "Espresso", 8.0)]
RESOLUTION = (64, 64)
SPP, SEEDS = 512, 8  # Mitsuba paths per pixel per seed, and seeds
RADIANCE = 1.0e6
MS_SPP = 512


def _mitsuba_pair(scene, medium, folder: Path) -> float:
    import mitsuba_tank

    c = medium.n_channels
    start = time.perf_counter()
    for name, (sa, ss, g) in {"reference": (np.zeros(c), np.zeros(c), np.zeros(c)),
                              "measurement": (np.asarray(medium.sigma_a), np.asarray(medium.sigma_s),
                                              np.asarray(medium.g))}.items():
        imgs = np.stack([mitsuba_tank.render(scene, sa, ss, g, RADIANCE, spp=SPP, seed=1000 + 17 * s)[0]
                         for s in range(SEEDS)])
        mean = imgs.mean(axis=0)
        var = imgs.var(axis=0, ddof=1) / SEEDS
        top = mean.max(axis=(0, 1), keepdims=True)
        var = np.maximum(var, (1e-6 * top) ** 2)  # pixels no path reached
        write_exr(folder / f"{name}.exr", mean.astype(np.float32), scene.channels, {})
        write_exr(folder / f"{name}_var.exr", var.astype(np.float32), scene.channels, {})
    return time.perf_counter() - start


def _case(work: Path, label: str, material: str, volume: float) -> dict:
    folder = work / ("mitsuba_" + label.replace(" ", "_"))
    folder.mkdir(parents=True, exist_ok=True)
    scene = default_scene(resolution=RESOLUTION)
    setup = folder / "setup.toml"
    setup.write_text(scene_to_toml(scene))
    medium = find_material(material).medium(volume, 23000.0)
    t_render = 0.0
    if not (folder / "measurement.exr").exists():
        t_render = _mitsuba_pair(scene, medium, folder)
    out = {"label": label, "volume": volume, "t_render": t_render}
    truth = {ch: {"sigma_s": float(medium.sigma_s[i]), "sigma_t": float(medium.sigma_t[i]), "g": float(medium.g[i])}
             for i, ch in enumerate(scene.channels)}
    for mode in ("check", "correct"):
        t0 = time.perf_counter()
        rc = dilumen(["fit", str(folder / "measurement.exr"), "--variance", str(folder / "measurement_var.exr"),
                      "--reference", str(folder / "reference.exr"), "--reference-variance",
                      str(folder / "reference_var.exr"), "--setup", str(setup), "--multiple-scattering", mode,
                      "--ms-spp", str(MS_SPP), "--out", str(folder / f"fit_{mode}")])
        if rc != 0:
            raise RuntimeError(f"dilumen fit exited {rc}")
        out[f"t_{mode}"] = time.perf_counter() - t0
        result = json.loads((folder / f"fit_{mode}" / "fit.json").read_text())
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
        out[mode] = rows
    return out


def run(work: Path | None = None) -> str:
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return "## Fits of Mitsuba 3 photographs (issue 7)\n\nMitsuba 3 is not installed: skipped.\n"
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"])  # keep the photographs for a rerun
    if work is None:
        with tempfile.TemporaryDirectory(prefix="dilumen-mitsuba-") as tmp:
            cases = [_case(Path(tmp), *c) for c in CASES]
    else:
        cases = [_case(work, *c) for c in CASES]
    lines = []
    for c in cases:
        for ss, co in zip(c["check"], c["correct"]):
            lines.append(f"| {c['label']} ({c['volume']:g} ml) | {ss['channel']} | "
                         f"{(co['ms'] or 0):.0%} | {ss['sigma_s']:+.1%} / {ss['sigma_t']:+.1%} / {ss['g']:+.3f} | "
                         f"{co['sigma_s']:+.1%} ± {co['sigma_s_std']:.1%} / {co['sigma_t']:+.1%} ± "
                         f"{co['sigma_t_std']:.1%} / {co['g']:+.3f} ± {co['g_std']:.3f} | {co['iterations']}"
                         f"{'' if co['converged'] else ' (not converged)'} |")
    times = ", ".join(f"{c['label']}: Mitsuba {c['t_render']:.0f} s, single {c['t_check']:.0f} s, corrected "
                      f"{c['t_correct']:.0f} s" for c in cases)
    return f"""## Fits of Mitsuba 3 photographs (issue 7)

Mitsuba 3 (scalar_rgb, volpath) renders the reference and the measurement
({RESOLUTION[0]}×{RESOLUTION[1]}, {SEEDS} seeds × {SPP} paths per pixel, variance from the
seeds' spread); `dilumen fit` with the single-scattering model and with
`--multiple-scattering correct` ({MS_SPP} paths per pixel of our renderer per correction).
Errors of σs / σt (relative) / g (absolute); MS the share the correction found.

| case | ch | MS | single scattering σs / σt / g | corrected σs / σt / g | corrections |
|---|---|---|---|---|---|
{chr(10).join(lines)}

Times: {times}.
"""


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None))
