"""HDR merging against OpenCV (issue 4).

The same bracketed stacks, simulated by ``data_synthetic.camera`` from a known radiance
image of the tank (the bulb and its faint glow, dynamic range > 10⁶), are merged by
``measure.measure_stack`` and by OpenCV's ``MergeDebevec`` and ``MergeRobertson``, each
with the response its own calibration recovers (``CalibrateDebevec``,
``CalibrateRobertson``). OpenCV takes only 8-bit frames, so the comparison is on sRGB
JPEG stacks; the 16-bit linear TIFF stack is merged by this code alone.

Error: the median over pixels of |merged / (k · truth) − 1|, k the per-channel scale
that best matches the truth (calibrated responses have arbitrary units), over the pixels
that every method marks valid (OpenCV marks none invalid: there, all pixels with a
non-zero truth) and over a dynamic range of 10⁶.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from data_synthetic.camera import SensorModel, plan_exposures, simulate_stack, write_stack
from measure import measure_stack
from model import Medium, default_scene, prepare_render, render
from model.imageio import read_image

SIZE = 256


def _truth():
    scene = default_scene(resolution=(SIZE, SIZE))
    medium = Medium.hg([1e-5, 2e-5, 4e-5], [0.002, 0.0025, 0.003], [0.92, 0.9, 0.85])
    return np.asarray(render(prepare_render(scene), medium), np.float64)


def _median_error(merged, truth, valid):
    errs = []
    for c in range(truth.shape[-1]):
        v = valid[..., c] & (truth[..., c] > 0) & np.isfinite(merged[..., c]) & (merged[..., c] > 0)
        k = np.median(merged[..., c][v] / truth[..., c][v])
        errs.append(np.abs(merged[..., c][v] / (k * truth[..., c][v]) - 1))
    return float(np.median(np.concatenate(errs)))


def _opencv(folder, exposures):
    import cv2

    files = sorted(folder.glob("*.jpg"), key=lambda p: p.name)
    times = np.asarray(exposures, np.float32)
    out = {}
    for name, cal, merge in (("OpenCV MergeDebevec", cv2.createCalibrateDebevec, cv2.createMergeDebevec),
                             ("OpenCV MergeRobertson", cv2.createCalibrateRobertson, cv2.createMergeRobertson)):
        start = time.perf_counter()  # reading included, as it is for dilumen
        images = [cv2.imread(str(p)) for p in files]  # BGR, 8 bit
        response = cal().process(images, times)
        hdr = merge().process(images, times, response)
        elapsed = time.perf_counter() - start
        out[name] = (np.asarray(hdr[..., ::-1], np.float64), elapsed)
    return out


def run() -> str:
    import cv2  # noqa: F401  (fail early when the bench extra is missing)

    truth = _truth()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sensor = SensorModel(full_well=40000)
        exposures = plan_exposures(truth, sensor, stops=1.0)
        stack = simulate_stack(truth, exposures, sensor, seed=1)
        truth_dn = truth * sensor.sensitivity / sensor.gain
        write_stack(tmp / "jpeg", stack, ("R", "G", "B"), "jpeg")
        write_stack(tmp / "tiff", stack, ("R", "G", "B"), "tiff")

        results = {}
        for response in ("srgb", "calibrate"):
            measure_stack(tmp / "jpeg", response=response)  # warm caches (imports, OIIO)
            start = time.perf_counter()
            rad, var, _, _ = measure_stack(tmp / "jpeg", response=response)
            results[f"dilumen ({response})"] = (rad, time.perf_counter() - start, np.isfinite(var))
        start = time.perf_counter()
        rad, var, _, _ = measure_stack(tmp / "jpeg", response="srgb", align="off")
        results["dilumen (srgb, --align off)"] = (rad, time.perf_counter() - start, np.isfinite(var))
        for name, (hdr, elapsed) in _opencv(tmp / "jpeg", exposures).items():
            results[name] = (hdr, elapsed, np.ones(truth.shape, bool))
        common = np.ones(truth.shape, bool)
        for _, _, valid in results.values():
            common &= valid
        span = truth_dn[common & (truth_dn > 0)]
        for name, (hdr, elapsed, valid) in results.items():
            rows.append((f"JPEG, {len(exposures)} frames", name, _median_error(hdr, truth_dn, common),
                         _median_error(hdr, truth_dn, valid), elapsed))

        start = time.perf_counter()
        rad, var, _, _ = measure_stack(tmp / "tiff")
        elapsed = time.perf_counter() - start
        valid = np.isfinite(var)
        z = ((rad - truth_dn) / np.sqrt(var))[valid & (truth_dn > 0)]
        tiff_err = _median_error(rad / 1.0, truth_dn, valid)
        pos = valid & (truth_dn > 0)
        abs_err = float(np.median(np.abs(rad[pos] / truth_dn[pos] - 1)))
        tiff_row = (f"16-bit TIFF, {len(exposures)} frames", "dilumen (linear)", tiff_err, tiff_err, elapsed)
        rows.append(tiff_row)
        frame = read_image(next((tmp / "jpeg").glob("*.jpg")))[0]

    lines = [
        "HDR merge of the same simulated stacks (`benchmarks/bench_measure.py`): the tank at "
        f"{SIZE}×{SIZE}, milk-like glow, sensor full well 40 000 e⁻, one stop apart; "
        f"dynamic range over the common valid pixels {span.max() / span.min():.1e}. Error = median "
        "|merged/(k·truth) − 1| with k the best per-channel scale; time from reading the files to the merged image, 2 cores "
        f"(frames {frame.shape[1]}×{frame.shape[0]}).",
        "",
        "| stack | method | median error, common pixels | median error, own valid pixels | time (s) |",
        "|---|---|---|---|---|",
    ]
    for stack_name, name, common_err, own_err, elapsed in rows:
        lines.append(f"| {stack_name} | {name} | {100 * common_err:.2f} % | {100 * own_err:.2f} % | {elapsed:.2f} |")
    lines += ["", f"16-bit TIFF in absolute units (no scale fitted): median error {100 * abs_err:.3f} %, "
              f"(merged − truth)/σ standard deviation {z.std():.3f} over {z.size} valid samples."]
    lines += ["", "The rest of dilumen's time is the alignment test, which OpenCV's merges do not make: "
              "`--align auto` registers neighbouring frames, and only if they seem to move every pair up to "
              "three apart, keeping the shifts only if they make the frames agree better; `--align off` is the "
              "merge alone, the like-for-like comparison with OpenCV."]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
