"""The corrected fit of a photograph wider than its correction image (issue 7).

`dilumen fit --multiple-scattering correct` renders its Monte Carlo correction on an image
at most ``--ms-size`` pixels across (default 64, before 128), so a photograph of 256 pixels
gets one 4× coarser, and with ``--ms-size 128`` 2× coarser (fit.multiple ``_Grids``: the ratio's
radial profile evaluated at the photo's pixels, from coarse pixels that average it with the
photo's own S). bench_multiple's
photographs are 64 pixels across, as wide as their correction: this is the path every
real photograph takes.

Espresso at its published dilution (8 ml in 23 l, ~22 % multiple scattering), default
tank, 256×256 pixels, 2048 paths per pixel (``dilumen synth``, 16-bit TIFF stacks) →
``dilumen measure`` → ``dilumen fit`` single scattering and corrected on 128- and 64-pixel
correction images at the same cost. Targets as bench_multiple's.

Run: ``python benchmarks/bench_large.py [WORKDIR]`` (a WORKDIR keeps the photographs).
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import bench_multiple

LABEL, MATERIAL, VOLUME = "espresso", "Espresso", 8.0
RESOLUTION = (256, 256)
PHOTO_SPP = 2048  # 16× bench_multiple's pixels at ¼ of its paths: 4× its paths per channel
MS_SPP = 2048  # `dilumen fit`'s default paths per pixel per correction (a mode that names none)
# `dilumen fit`'s defaults (a 64-pixel correction of 2048 paths), and at the same cost one 2×
# coarser than the photograph instead of 4× (until stop 36: 128 px × 256 paths and 64 × 1024)
MODES = ("check", "correct:128:512", "correct")
SEED = 321


def _text(case: dict) -> str:
    lines = []
    for rows in zip(*(case[m] for m in MODES)):
        single, *corrected = rows
        cells = [f"{single['sigma_s']:+.1%} / {single['sigma_t']:+.1%} / {single['g']:+.3f}"]
        for r in corrected:
            corr = r["correction"] or {}
            cells.append(f"{r['sigma_s']:+.1%} ± {r['sigma_s_std']:.1%} / {r['sigma_t']:+.1%} ± {r['sigma_t_std']:.1%} / "
                         f"{r['g']:+.3f} ± {r['g_std']:.3f} ({corr.get('iterations', '–')}"
                         f"{'' if corr.get('converged') else ', not converged'})"
                         f"{'' if bench_multiple._meets(r) else ' **no**'}")
        lines.append(f"| {single['channel']} | {single['ms']:.0%} | " + " | ".join(cells) + " |")
    n_ok = {m: sum(bench_multiple._meets(r) for r in case[m]) for m in MODES[1:]}
    pixels = {m: (case[m][0]["correction"] or {}).get("image_pixels") for m in MODES[1:]}
    heads = " | ".join(f"corrected, {pixels[m][0]}×{pixels[m][1]} correction" if pixels[m] else "corrected"
                       for m in MODES[1:])
    return f"""## A photograph wider than its correction image (issue 7)

{LABEL.capitalize()} ({VOLUME:g} ml in 23 l), default tank, {RESOLUTION[0]}×{RESOLUTION[1]} pixels, {case['spp']} paths
per pixel with all orders (`dilumen synth`, 16-bit TIFF stacks) → `dilumen measure` → `dilumen fit`:
single scattering, and `--multiple-scattering correct` with its defaults (`--ms-size 64
--ms-spp 2048`: a correction image 4× coarser than the photograph; κ = 0) and, at the same cost,
`--ms-size 128 --ms-spp 512` (2× coarser, ¼ of the paths per pixel).
Errors of σs / σt (relative) / g (absolute) ± the reported std, (corrections); MS the share
in the truth's render; **no** where σs or σt is off by more than 3 %, g by more than 0.02, or the
corrections did not converge within 5 (bench_multiple's targets).

| ch | MS | single scattering | {heads} |
|---|---|---|---|---|
{chr(10).join(lines)}

Channels within the targets: {", ".join(f"{n_ok[m]} of 3 ({pixels[m][0] if pixels[m] else '?'} px)" for m in MODES[1:])}.
Times: photographs {f"{case['t_synth']:.0f} s" if case['t_synth'] >= 1 else "kept from an earlier run"}, single {case['t_check']:.0f} s, corrected {case['t_correct:128:512']:.0f} s
(128 px) and {case['t_correct']:.0f} s (64 px).
"""


def run(work: Path | None = None) -> str:
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"])
    reuse = bool(os.environ.get("DILUMEN_BENCH_REUSE"))
    if work is None:
        with tempfile.TemporaryDirectory(prefix="dilumen-large-") as tmp:
            return _text(bench_multiple._case(Path(tmp), LABEL, MATERIAL, VOLUME, PHOTO_SPP, SEED, modes=MODES,
                                              resolution=RESOLUTION, ms_spp=MS_SPP))
    work.mkdir(parents=True, exist_ok=True)
    return _text(bench_multiple._case(work / "large", LABEL, MATERIAL, VOLUME, PHOTO_SPP, SEED, reuse_fits=reuse,
                                      modes=MODES, resolution=RESOLUTION, ms_spp=MS_SPP))


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None))
