"""The ``dilumen`` command line: thin wrappers that parse options and call the stages.

Exit status (DESIGN.md): 0 on success, 2 on bad input or usage — one line on stderr
naming the file, key, option or value — and 1 on an internal error.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
from pathlib import Path

from . import __version__

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT = 0, 1, 2
# `dilumen fit --ms-spp`: Monte Carlo paths per pixel of each correction. Where multiple
# scattering adds 22-26 % (shampoo, espresso), the correction's noise was 64-85 % of σs's
# variance at 1024 (σs's std 1.4-2.4 %, 1.1-2.0 % of it the map's), and espresso's B came out
# −3.4 % at 128×128 (−1.8 and −0.7 % with two other correction seeds); at 2048 σs's std was
# 1.2-1.3 % and B +0.2 / −0.5 % (benchmarks/RESULTS.md, "Beyond single scattering").
FIT_SPP = 2048
# `dilumen fit --ms-dominant-spp`: where multiple scattering dominates, the corrections are
# --ms-dominant-batches (fit.multiple.DOMINANT_BATCHES: 4, 8, 16, 32, 64) batches of this many
# paths per pixel (1024 growing to 16384; 1024 / 4 was the batch before --ms-spp went to 2048).
DOMINANT_SPP = 256
# --ms-dominant-batches' default, as written: fit.multiple.DOMINANT_BATCHES (a test keeps them
# one; the parser does not import jax)
DOMINANT_BATCHES = "4,8,16,32,64"
MAX_CORRECTIONS = 5  # fit.multiple.MsSettings.max_iterations: a schedule no longer than the iteration


class UsageError(Exception):
    """Bad command-line usage; the message is one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        raise UsageError(f"{self.prog}: {message}")


def channel_values(option: str, text: str, n_channels: int, *, minimum=None, maximum=None,
                   open_interval=False, positive=False) -> list[float]:
    """Parse a comma-separated per-channel value (one value applies to every channel)."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise UsageError(f"{option}: not a number or comma-separated list of numbers: {text!r}") from None
    if len(values) == 1:
        values = values * n_channels
    if len(values) != n_channels:
        raise UsageError(f"{option}: {len(parts)} values given for {n_channels} channels: {text!r}")
    for v in values:
        if not math.isfinite(v):
            raise UsageError(f"{option}: values must be finite, got {text!r}")
        if positive and v <= 0:
            raise UsageError(f"{option}: values must be positive, got {text!r}")
        if minimum is not None and v < minimum:
            raise UsageError(f"{option}: values must be at least {minimum}, got {text!r}")
        if open_interval and maximum is not None and not (-maximum < v < maximum):
            raise UsageError(f"{option}: values must lie strictly between -{maximum} and {maximum}, got {text!r}")
    return values


def _output_path(option: str, path: str, suffixes: tuple[str, ...]) -> Path:
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise UsageError(f"{option}: {path!r} must end in {' or '.join(suffixes)}")
    if not p.parent.exists():
        raise UsageError(f"{option}: the folder {str(p.parent)!r} does not exist")
    return p


# --------------------------------------------------------------------------- commands


def cmd_render(args) -> int:
    import numpy as np

    from model import Medium, load_setup, prepare_render, render
    from model.imageio import write_exr, write_preview

    scene = load_setup(args.setup)
    n = scene.n_channels
    sigma_a = channel_values("--sigma-a", args.sigma_a, n, minimum=0.0)
    sigma_s = channel_values("--sigma-s", args.sigma_s, n, minimum=0.0)
    g = channel_values("--g", args.g, n, maximum=1.0, open_interval=True)
    radiance = channel_values("--source-radiance", args.source_radiance, n, positive=True)
    out = _output_path("--out", args.out, (".exr",))
    preview = _output_path("--preview", args.preview, (".png", ".jpg", ".jpeg")) if args.preview else None
    geom = prepare_render(scene)
    image = np.asarray(render(geom, Medium.hg(sigma_a, sigma_s, g), np.asarray(radiance)))
    attrs = {"dilumen:version": __version__, "dilumen:units": "radiance at the camera, source radiance units"}
    write_exr(out, image, scene.channels, attrs)
    if preview is not None:
        write_preview(preview, image)
    print(f"wrote {out}" + (f" and {preview}" if preview else ""))
    return EXIT_OK


def cmd_demo(args) -> int:
    """The whole pipeline on built-in synthetic data: Monte Carlo photographs (all orders)
    of a dilute published material taken as exposure stacks by the camera simulator,
    merged, fitted, and the recovered parameters printed beside the truth."""
    import json
    import shutil
    import tempfile
    import time

    from data_synthetic.synth import SynthOptions, synthesize
    from fit import build_problem, fit_least_squares
    from fit.mcmc import McmcSettings, run_mcmc
    from fit.result import fit_summary
    from measure import measure_stack
    from model import default_scene, scene_to_toml
    from model.bundle import Bundle, write_bundle
    from model.imageio import atomic_directory, write_preview
    from model.materials import find_material
    from reports.report import build_report

    start = time.time()
    scene = default_scene(resolution=(128, 128))
    material, volume, total = find_material("Lowfat Milk"), 0.3, 23000.0
    medium = material.medium(volume, total)
    with atomic_directory(args.out) as tmp:
        (tmp / "setup.toml").write_text(scene_to_toml(scene))
        print(f"1/3 Monte Carlo photographs (all orders) of {material.name}, {volume} ml in {total:.0f} ml, "
              f"as 16-bit exposure stacks")
        work = Path(tempfile.mkdtemp(prefix="dilumen-demo-"))
        bundles = {}
        try:
            truth = synthesize(work / "synth", scene, medium, 1.0, SynthOptions(spp=64, seed=args.seed, stack="tiff"),
                               material={"name": material.name}, concentration={"volume_ml": volume, "total_ml": total})
            print("2/3 merging the stacks (noise model from the frames, variance per pixel)")
            for name in ("reference", "measurement"):
                radiance, variance, channels, meta = measure_stack(work / "synth" / name)
                write_bundle(tmp / name, radiance, variance, channels, meta)
                bundles[name] = Bundle(radiance=radiance, variance=variance, channels=tuple(channels), meta=meta,
                                       source=str(tmp / name))
                write_preview(tmp / f"{name}.png", radiance)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        (tmp / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
        print("3/3 fitting (Levenberg-Marquardt, then a short emcee run)")
        problem = build_problem(scene, bundles["measurement"], bundles["reference"], model_error=0.01)
        lsq = fit_least_squares(problem)
        mcmc = run_mcmc(problem, lsq, McmcSettings(walkers=32, steps=1000, seed=args.seed, chains=tmp / "chains.h5"))
        ms = {ch: truth["render"]["glow"][ch]["multiple_scattering_fraction"] for ch in scene.channels}
        result, warnings = fit_summary(problem, lsq, mcmc=mcmc, ms_fraction=ms,
                                       concentration={"volume_ml": volume, "total_ml": total})
        write_fit_folder(tmp, problem, lsq, result, mcmc=mcmc, seed=args.seed)
        h, w = problem.shape
        write_preview(tmp / "model.png", lsq.model.T.reshape(h, w, -1))
        (tmp / "report.html").write_text(build_report(tmp))
    _print_estimates(result, truth["tank"])
    for line in warnings:
        print(f"warning: {line}")
    print(f"wrote {args.out}/ (report.html, fit.json, posterior, chains.h5, truth.json, bundles, previews) in "
          f"{time.time() - start:.0f} s")
    return EXIT_OK


def _medium_from_options(args, scene, *, allow_none=False):
    """(medium, provenance) from --material/--volume-ml/--total-ml or --sigma-a/--sigma-s/--g."""
    import numpy as np

    from model import Medium
    from model.materials import PUBLISHED_TOTAL_ML, find_material
    from model.media import concentration

    explicit = [o for o, v in (("--sigma-a", args.sigma_a), ("--sigma-s", args.sigma_s), ("--g", args.g)) if v is not None]
    if args.material is not None and explicit:
        raise UsageError(f"--material and {explicit[0]} are exclusive: give a material or explicit coefficients")
    n = scene.n_channels
    if args.material is not None:
        if args.volume_ml is None:
            raise UsageError("--volume-ml is required with --material")
        material = find_material(args.material)
        if tuple(scene.channels) != material.channels:
            raise UsageError(f"--material: the table has channels {', '.join(material.channels)}; the setup has "
                             f"{', '.join(scene.channels)}")
        total = PUBLISHED_TOTAL_ML if args.total_ml is None else args.total_ml
        try:
            c = concentration(args.volume_ml, total)
        except Exception as e:  # noqa: BLE001 - reworded with the option names
            raise UsageError(f"--volume-ml/--total-ml: {e}") from None
        sigma_a, sigma_s, g = material.coefficients(args.volume_ml, total)
        provenance = dict(material=material.as_dict(), concentration={"volume_ml": args.volume_ml,
                                                                     "total_ml": total, "c": c})
        return Medium.hg(sigma_a, sigma_s, g), provenance
    if explicit:
        missing = [o for o, v in (("--sigma-a", args.sigma_a), ("--sigma-s", args.sigma_s), ("--g", args.g))
                   if v is None]
        if missing:
            raise UsageError(f"{missing[0]} is required with explicit coefficients")
        if args.volume_ml is not None or args.total_ml is not None:
            raise UsageError("--volume-ml/--total-ml go with --material")
        sigma_a = channel_values("--sigma-a", args.sigma_a, n, minimum=0.0)
        sigma_s = channel_values("--sigma-s", args.sigma_s, n, minimum=0.0)
        g = channel_values("--g", args.g, n, maximum=1.0, open_interval=True)
        return Medium.hg(np.array(sigma_a), np.array(sigma_s), np.array(g)), {}
    if allow_none:
        return None, {}
    raise UsageError("give --material NAME --volume-ml V, or --sigma-a, --sigma-s and --g")


def cmd_synth(args) -> int:
    from data_synthetic.camera import SensorModel
    from data_synthetic.synth import SynthOptions, estimates_dict, synthesize
    from model import load_setup

    scene = load_setup(args.setup)
    medium, provenance = _medium_from_options(args, scene)
    if args.spp <= 0:
        raise UsageError(f"--spp must be a positive integer, got {args.spp}")
    if args.orders not in ("1", "all"):
        raise UsageError(f"--orders must be 1 or all, got {args.orders!r}")
    radiance = channel_values("--source-radiance", args.source_radiance, scene.n_channels, positive=True)
    exposures = None
    if args.exposures:
        exposures = tuple(channel_values("--exposures", args.exposures, len(args.exposures.split(",")),
                                         positive=True))
        if len(set(exposures)) != len(exposures):
            raise UsageError("--exposures: duplicate exposure times")
    try:
        sensor = SensorModel(gain=args.gain, full_well=args.full_well, read_noise=args.read_noise,
                             black_level=args.black_level, bit_depth=args.bit_depth, sensitivity=args.sensitivity,
                             vignetting=args.vignetting, jitter=args.jitter, glare=args.glare)
    except Exception as e:  # noqa: BLE001
        raise UsageError(str(e)) from None
    out = Path(args.out)
    if not out.parent.exists() if str(out.parent) else False:
        raise UsageError(f"--out: the folder {str(out.parent)!r} does not exist")
    options = SynthOptions(spp=args.spp, max_order=1 if args.orders == "1" else None, seed=args.seed,
                           stack=args.stack, sensor=sensor, stops=args.stops, max_frames=args.frames,
                           exposures=exposures)
    natural = None
    if provenance.get("material"):
        mat = provenance["material"]["natural"]
        natural = {ch: {k: mat[ch][k] for k in ("sigma_a", "sigma_s", "sigma_t", "g")} for ch in scene.channels}
    truth = synthesize(out, scene, medium, radiance, options, material=provenance.get("material"),
                       concentration=provenance.get("concentration"), natural=natural)
    ms = truth["render"]["glow"]
    fractions = ", ".join(f"{ch} {v['multiple_scattering_fraction']:+.1%}" for ch, v in ms.items()
                          if v["multiple_scattering_fraction"] is not None)
    print(f"wrote {out}/reference, {out}/measurement and {out}/truth.json"
          + (f"; multiple scattering adds {fractions} to the single-scattered glow" if fractions else ""))
    del estimates_dict
    return EXIT_OK


def cmd_materials(args) -> int:
    import json

    from model.materials import CITATION, find_material, materials

    if args.name:
        m = find_material(args.name)
        if args.json:
            print(json.dumps(m.as_dict(), indent=2))
            return EXIT_OK
        print(f"{m.name} — natural concentration, 1/mm ({CITATION})")
        print(f"{'':4}{'sigma_s':>12}{'sigma_a':>12}{'sigma_t':>12}{'g':>8}")
        for i, ch in enumerate(m.channels):
            print(f"{ch:4}{m.sigma_s[i]:12.5g}{m.sigma_a[i]:12.5g}{m.sigma_s[i] + m.sigma_a[i]:12.5g}{m.g[i]:8.3f}")
        print(f"published dilution: {m.volume_ml:g} ml in 23000 ml; there sigma_t = "
              + ", ".join(f"{v:.4g}" for v in m.published_sigma_t) + " /mm")
        return EXIT_OK
    rows = materials()
    if args.json:
        print(json.dumps([m.as_dict() for m in rows], indent=2))
        return EXIT_OK
    print(f"{len(rows)} materials of {CITATION}; natural sigma_s (1/mm) and g, R/G/B")
    width = max(len(m.name) for m in rows)
    for m in rows:
        ss = "/".join(f"{v:.4g}" for v in m.sigma_s)
        gg = "/".join(f"{v:.3f}" for v in m.g)
        print(f"  {m.name:<{width}}  sigma_s {ss:<26} g {gg:<18} ({m.volume_ml:g} ml in 23 l)")
    return EXIT_OK


def cmd_measure(args) -> int:
    import json

    from measure import measure_stack
    from model.bundle import write_bundle

    response_meta = None
    if args.response_from:
        meta_path = Path(args.response_from) / "meta.json"
        if not meta_path.exists():
            raise UsageError(f"--response-from: {meta_path} does not exist")
        response_meta = json.loads(meta_path.read_text())
    out = Path(args.out)
    if str(out.parent) and not out.parent.exists():
        raise UsageError(f"--out: the folder {str(out.parent)!r} does not exist")
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task("measure", total=4)

        def step(_what):
            bar.advance(task)

        radiance, variance, channels, meta = measure_stack(
            args.stack, response=args.response, black_level=args.black_level, white_level=args.white_level,
            dark=args.dark, align=args.align, response_meta=response_meta, variance=args.variance, progress=step)
        meta["software"] = f"dilumen {__version__}"
        write_bundle(out, radiance, variance, channels, meta)
    sat = meta["saturation"]
    src = meta.get("source") or {}
    n_valid = int(round(sat["valid_fraction"] * radiance.shape[0] * radiance.shape[1]))
    print(f"wrote {out}: {len(meta['frames'])} frames, {n_valid} valid pixels ({sat['valid_fraction']:.2%})"
          + (f", bulb at ({src['x']:.1f}, {src['y']:.1f}) px, radius {src['radius_px']:.1f} px" if src else ""))
    return EXIT_OK


def write_fit_folder(folder: Path, problem, lsq, result: dict, mcmc=None, seed: int = 0) -> None:
    """fit.json, posterior.npz (draws of sigma_a, sigma_s, g per channel), measured.exr,
    model.exr and residual.exr (measurement - model over sigma) into ``folder``."""
    import json

    import numpy as np

    from fit.result import physical_draws, posterior_samples
    from model.imageio import write_exr

    h, w = problem.shape

    def image(x):
        return np.asarray(x).T.reshape(h, w, -1)

    resid = np.where(problem.mask, (problem.measurement - lsq.model) * lsq.weights, np.nan)
    draws = physical_draws(posterior_samples(problem, lsq, mcmc=mcmc, seed=seed))
    (folder / "fit.json").write_text(json.dumps(result, indent=2) + "\n")
    with open(folder / "posterior.npz", "wb") as fh:
        np.savez(fh, **{ch: d[:: max(1, len(d) // 4000)].astype(np.float64) for ch, d in draws.items()})
    content = {"measured.exr": (np.where(problem.mask, problem.measurement, np.nan),
                                "the measurement as fitted; NaN where masked"),
               "model.exr": (lsq.model, "fitted model of the measurement"),
               "residual.exr": (resid, "(measurement - model) / sigma; NaN where masked")}
    for name, (data, text) in content.items():
        write_exr(folder / name, image(data), problem.channels, {"dilumen:content": text})


def cmd_fit(args) -> int:
    import shutil

    import numpy as np

    from data_synthetic.montecarlo import multiple_scattering_share
    from fit import build_problem, fit_least_squares
    from fit.result import fit_summary
    from model import load_setup
    from model.bundle import read_bundle
    from model.imageio import atomic_directory

    scene = load_setup(args.setup)
    if args.model_error < 0:
        raise UsageError(f"--model-error: must be at least 0, got {args.model_error}")
    _at_least("--ms-spp", args.ms_spp, 8)
    _at_least("--ms-dominant-spp", args.ms_dominant_spp, 1)
    dominant_batches = _batches("--ms-dominant-batches", args.ms_dominant_batches)
    if args.ms_dominant_pool is not None:
        _at_least("--ms-dominant-pool", args.ms_dominant_pool, 0)
    _at_least("--ms-size", args.ms_size, 8, " pixels")
    if args.mcmc and (args.walkers < 8 or args.steps < 1):  # before the fit, not after it
        raise UsageError(f"--walkers must be at least 8 and --steps at least 1 (got {args.walkers}, {args.steps})")
    concentration = None
    if args.volume_ml is not None:
        if args.volume_ml <= 0 or args.total_ml <= 0:
            raise UsageError("--volume-ml and --total-ml must be positive")
        if args.volume_ml > args.total_ml:
            raise UsageError(f"--volume-ml {args.volume_ml} exceeds --total-ml {args.total_ml}")
        concentration = {"volume_ml": args.volume_ml, "total_ml": args.total_ml}
    out = Path(args.out)
    if str(out.parent) and not out.parent.exists():
        raise UsageError(f"--out: the folder {str(out.parent)!r} does not exist")
    meas = read_bundle(args.measurement, args.variance, "MEASUREMENT")
    ref = read_bundle(args.reference, args.reference_variance, "--reference")
    problem = build_problem(scene, meas, ref, model_error=args.model_error)
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    mode = "ignore" if not args.ms_check else args.multiple_scattering
    correction = fitted = None
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), transient=True) as bar:
        task = bar.add_task("least squares (Levenberg-Marquardt)", total=None)
        lsq = fit_least_squares(problem)
        ms = None
        if mode == "check":
            bar.update(task, description="multiple-scattering check (Monte Carlo)")
            from fit.multiple import medium_at

            ms = multiple_scattering_share(scene, medium_at(lsq.q), np.exp(lsq.q[:, 3]), seed=args.seed)
        elif mode == "correct":
            from data_synthetic.montecarlo import render_glow_orders
            from fit.multiple import correction_summary, fit_settings, fit_with_ms_correction

            settings = fit_settings(args.ms_spp, args.ms_size, args.seed, args.ms_dominant_spp, dominant_batches,
                                    args.ms_dominant_pool)
            # With the derivative tallies (1.3-1.45x the Monte Carlo time): the fixed point's gain (fit.multiple)
            render = functools.partial(render_glow_orders, tallies=True)
            fitted = fit_with_ms_correction(problem, render, settings, single=lsq,
                                            progress=lambda text: bar.update(task, description=text))
            problem, lsq = fitted.problem, fitted.lsq
            correction = correction_summary(fitted, problem.channels)
    mcmc = None
    chains = out.parent / f".{out.name}.chains.h5"  # kept beside --out until the run completes: resumable
    if args.mcmc:
        from fit.mcmc import McmcSettings, run_mcmc

        mcmc_settings = McmcSettings(walkers=args.walkers, steps=args.steps, seed=args.seed, chains=chains)
        if fitted is None:
            mcmc = run_mcmc(problem, lsq, mcmc_settings)
        else:
            # emcee samples the last corrected fit with its map fixed (walkers from that fit's own
            # covariance); the draws are then widened to the fixed point's (fit.multiple.widen_draws)
            from fit.multiple import widen_draws

            # (at the fit's own optimum: the draws are then moved by the jackknife's bias, as the estimate was)
            shift = -fitted.subtracted
            mcmc = run_mcmc(problem, dataclasses.replace(lsq, q=lsq.q - shift, cov=fitted.cov_one_fit), mcmc_settings)
            mcmc = dataclasses.replace(mcmc, draws=widen_draws(mcmc.draws, problem.channels, fitted.cov_one_fit,
                                                               lsq.cov, shift))
            for ch in problem.channels:
                correction[ch]["mcmc_draws_widened"] = True
    result, warnings = fit_summary(problem, lsq, mcmc=mcmc, ms_fraction=ms, concentration=concentration,
                                   seed=args.seed, correction=correction)
    result["multiple_scattering"] = mode
    if mcmc is not None:
        laplace, _ = fit_summary(problem, lsq, seed=args.seed, correction=correction)
        result["laplace"] = laplace["estimates"]
    result.update(software=f"dilumen {__version__}", measurement=str(args.measurement), reference=str(args.reference),
                  setup=str(args.setup), model_error=args.model_error)
    with atomic_directory(out) as tmp:
        write_fit_folder(tmp, problem, lsq, result, mcmc=mcmc, seed=args.seed)
        if mcmc is not None:
            shutil.move(str(chains), str(tmp / "chains.h5"))
    _print_estimates(result)
    for line in warnings:
        print(f"warning: {line}", file=sys.stderr)
    print(f"wrote {out}/fit.json")
    return EXIT_OK


def _print_estimates(result: dict, truth: dict | None = None) -> None:
    for ch, est in result["estimates"].items():
        parts = []
        for key in ("sigma_a", "sigma_s", "sigma_t", "g"):
            v = est[key]
            text = f"{key} {v['value']:.4g} ± {v['std']:.2g}"
            if truth is not None:
                text += f" (true {truth[ch][key]:.4g})"
            parts.append(text)
        print(f"{ch}: " + ", ".join(parts))

# --------------------------------------------------------------------------- reports


def _write_text(path: str, text: str, option: str = "--out") -> None:
    from model.imageio import atomic_path

    if Path(path).exists() and Path(path).is_dir():
        raise UsageError(f"{option}: {path!r} is a folder")
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _emit(text: str, out: str | None) -> None:
    """Write ``text`` to ``out`` (atomically) or, without it, print it."""
    if out:
        _write_text(out, text)
        print(f"wrote {out}")
    else:
        sys.stdout.write(text)


def _parse_add(text: str) -> tuple[str, float]:
    name, sep, amount = str(text).rpartition(":")
    if not sep or not name.strip():
        raise UsageError(f"--add: expected NAME_OR_FIT:ML, got {text!r}")
    try:
        ml = float(amount)
    except ValueError:
        raise UsageError(f"--add {text!r}: the amount {amount!r} is not a number of ml") from None
    if not math.isfinite(ml) or ml <= 0:
        raise UsageError(f"--add {text!r}: the amount must be a positive number of ml")
    return name.strip(), ml


def _at_least(option: str, value: int, least: int, unit: str = "") -> None:
    """A usage error unless an integer option is at least ``least``."""
    if value < least:
        raise UsageError(f"{option}: must be at least {least}{unit}, got {value}")


def _batches(option: str, text: str | None) -> tuple[int, ...]:
    """A comma-separated list of positive integers (a schedule of batches; None: the default,
    ``DOMINANT_BATCHES``), or a usage error."""
    text = DOMINANT_BATCHES if text is None else text
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{option}: a comma-separated list of whole numbers, got {text!r}") from None
    if not values or min(values) < 1:
        raise UsageError(f"{option}: every batch count must be at least 1, got {text!r}")
    if len(values) > MAX_CORRECTIONS:
        raise UsageError(f"{option}: at most {MAX_CORRECTIONS} corrections (the iteration's), got {text!r}")
    return values


def cmd_plan(args) -> int:
    import json

    import numpy as np

    from data_synthetic.montecarlo import multiple_scattering_share
    from fit.plan import MS_LIMIT, plan_dilution
    from model import Medium, load_setup
    from model.imageio import atomic_path
    from model.materials import PUBLISHED_TOTAL_ML, find_material

    if (args.material is None) == (args.guess is None):
        raise UsageError("plan: give one of --material NAME and --guess SIGMA_A,SIGMA_S,G")
    if not (math.isfinite(args.total_ml) and args.total_ml > 0):
        raise UsageError(f"--total-ml: must be a positive number, got {args.total_ml}")
    if not (math.isfinite(args.electrons) and args.electrons > 0):
        raise UsageError(f"--electrons: must be a positive number, got {args.electrons}")
    out = _output_path("--out", args.out, (".json",)) if args.out else None
    scene = load_setup(args.setup)
    if args.material is not None:
        material = find_material(args.material)
        if len(material.channels) != scene.n_channels:
            raise UsageError(f"--material {args.material!r}: {len(material.channels)} channels, the setup has "
                             f"{scene.n_channels}")
        natural = Medium.hg(material.sigma_a, material.sigma_s, material.g)
        label = material.name
        # the published concentration in this tank's liquid
        published_ml = material.volume_ml * args.total_ml / PUBLISHED_TOTAL_ML
    else:
        try:
            sigma_a, sigma_s, g = (float(v) for v in args.guess.split(","))
        except ValueError:
            raise UsageError(f"--guess: three numbers SIGMA_A,SIGMA_S,G (natural concentration, 1/mm) expected, "
                             f"got {args.guess!r}") from None
        if not (sigma_a >= 0 and sigma_s > 0 and -1 < g < 1) or not all(map(math.isfinite, (sigma_a, sigma_s))):
            raise UsageError(f"--guess {args.guess!r}: need sigma_a >= 0, sigma_s > 0 and -1 < g < 1")
        c = scene.n_channels
        natural = Medium.hg(np.full(c, sigma_a), np.full(c, sigma_s), np.full(c, g))
        label = f"guess {args.guess}"
        published_ml = None

    _at_least("--ms-spp", args.ms_spp, 8)
    _at_least("--fit-ms-spp", args.fit_ms_spp, 8)
    dominant_batches = _batches("--fit-ms-dominant-batches", args.fit_ms_dominant_batches)
    if args.fit_ms_dominant_pool is not None:
        _at_least("--fit-ms-dominant-pool", args.fit_ms_dominant_pool, 0)
    _at_least("--refine-spp", args.refine_spp, 8)
    _at_least("--refine", args.refine, 0)
    _at_least("--ms-size", args.ms_size, 8, " pixels")
    if args.photo_spp is not None:
        _at_least("--photo-spp", args.photo_spp, 1)
        if args.fit != "corrected":
            raise UsageError("--photo-spp: the render noise of synthetic photographs is planned for --fit corrected")
    if not (math.isfinite(args.model_error) and args.model_error >= 0):
        raise UsageError(f"--model-error: must be at least 0, got {args.model_error}")

    def share(sc, medium):
        ms = multiple_scattering_share(sc, medium, 1.0, spp=args.ms_spp, size=48, seed=args.seed)
        return np.array([np.nan if v is None else v for v in ms.values()])

    import functools

    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from data_synthetic.montecarlo import render_glow_orders
    from fit.multiple import fit_settings

    # the corrections the plan renders at every amount, and the fit it plans for (`dilumen fit`'s)
    render = functools.partial(render_glow_orders, tallies=True)
    settings = fit_settings(args.fit_ms_spp, args.ms_size, args.seed, DOMINANT_SPP, dominant_batches,
                            args.fit_ms_dominant_pool)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), transient=True) as bar:
        task = bar.add_task("planning", total=None)
        plan = plan_dilution(scene, natural, share, total_ml=args.total_ml, electrons=args.electrons, fit=args.fit,
                             progress=lambda text: bar.update(task, description=text), render=render,
                             settings=settings, spp=args.ms_spp, seed=args.seed, photo_spp=args.photo_spp,
                             model_error=args.model_error, published_ml=published_ml, refine=args.refine,
                             refine_spp=args.refine_spp)
    channels = scene.channels
    fit_text = ("dilumen fit --multiple-scattering correct" if args.fit == "corrected"
                else "a single-scattering fit")
    print(f"{label} in {args.total_ml:g} ml, {args.electrons:g} electrons per pixel in its best frame"
          + (f", Monte Carlo photographs of {args.photo_spp} paths per pixel" if args.photo_spp else "")
          + f", planned for {fit_text}")
    print(f"{'ml':>10} {'sigma_t max':>12} {'MS share':>9} {'std sigma_s':>12} {'std sigma_t':>12} {'std g':>8} "
          f"{'error':>7} {'frames':>6}" + ("  regime" if args.fit == "corrected" else ""))
    for r in plan.rows:
        mark = ((f"  finalist ({r.spp} paths)" if r.refined else "") + ("  <- recommended" if r is plan.best else "")
                + ("  <- published" if r is plan.published else ""))
        print(f"{r.volume_ml:10.4g} {np.max(r.sigma_t):12.3g} {100 * np.max(r.multiple_scattering):8.1f}% "
              f"{100 * np.max(r.std['sigma_s']):11.2f}% {100 * np.max(r.std['sigma_t']):11.2f}% "
              f"{np.max(r.std['g']):8.4f} {100 * r.error:6.2f}% {r.frames:6d}"
              f"{('  dominant' if r.dominant else '  ratio') if args.fit == 'corrected' else ''}{mark}")
    b = plan.best
    print(f"recommended: {b.volume_ml:.3g} ml (expected std of sigma_s {100 * np.max(b.std['sigma_s']):.2f}%, of "
          f"sigma_t {100 * np.max(b.std['sigma_t']):.2f}%, of g {np.max(b.std['g']):.4f}; multiple scattering "
          f"{100 * np.max(b.multiple_scattering):.1f}%)")
    if plan.published is not None:
        u = plan.published
        print(f"published: {u.volume_ml:.3g} ml (expected std of sigma_s {100 * np.max(u.std['sigma_s']):.2f}%, of "
              f"sigma_t {100 * np.max(u.std['sigma_t']):.2f}%; multiple scattering "
              f"{100 * np.max(u.multiple_scattering):.1f}%)")
    print(f"exposures: {b.frames} frames 2 stops apart, the shortest just filling the well at the bulb, the "
          f"longest {b.dynamic_range:.3g}x longer")
    if plan.ms_limit_ml is not None:
        print(f"multiple scattering stays below {100 * MS_LIMIT:.0f}% up to {plan.ms_limit_ml:.3g} ml")
    if out is not None:
        doc = {"software": f"dilumen {__version__}", "material": label, "total_ml": args.total_ml,
               "electrons": args.electrons, "photo_spp": args.photo_spp, "model_error": args.model_error,
               "channels": list(channels), "fit": plan.fit,
               # what the plan was computed with: its corrections (paths per pixel, image
               # size, seed) and the fit's paths per correction it planned for
               "ms_spp": args.ms_spp, "ms_size": args.ms_size, "fit_ms_spp": args.fit_ms_spp, "seed": args.seed,
               "recommended": _plan_row(b, channels),
               "published": None if plan.published is None else _plan_row(plan.published, channels),
               "ms_limit_ml": plan.ms_limit_ml,
               "rows": [_plan_row(r, channels) for r in plan.rows]}
        with atomic_path(out) as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {out}")
    return EXIT_OK


def _plan_row(row, channels) -> dict:
    return {"volume_ml": row.volume_ml, "expected_relative_error": row.error, "frames": row.frames,
            "dynamic_range": row.dynamic_range, "dominant_multiple_scattering": row.dominant,
            "spp": row.spp, "finalist": row.refined,
            "channels": {ch: {"sigma_t": float(row.sigma_t[i]),
                              "multiple_scattering_fraction": float(row.multiple_scattering[i]),
                              "std_sigma_s_relative": float(row.std["sigma_s"][i]),
                              "std_sigma_t_relative": float(row.std["sigma_t"][i]),
                              "std_g": float(row.std["g"][i])} for i, ch in enumerate(channels)}}


def cmd_predict(args) -> int:
    import json

    import numpy as np

    from model.estimates import load_estimate
    from reports.predict import Component, format_prediction, predict, predicted_medium

    if not args.add:
        raise UsageError("predict: give at least one --add NAME_OR_FIT:ML")
    if not (math.isfinite(args.total_ml) and args.total_ml > 0):
        raise UsageError(f"--total-ml: must be a positive number, got {args.total_ml}")
    if (args.render is None) != (args.image is None):
        raise UsageError("--render SETUP and --image FILE.exr go together")
    out = _output_path("--out", args.out, (".json",)) if args.out else None
    image = _output_path("--image", args.image, (".exr",)) if args.image else None
    comps = []
    for i, text in enumerate(args.add):
        name, ml = _parse_add(text)
        comps.append(Component(load_estimate(name, seed=args.seed + i), ml))
    pred = predict(comps, args.total_ml)
    pred["software"] = f"dilumen {__version__}"
    scene = None
    if image is not None:
        from model import load_setup

        scene = load_setup(args.render)
        if scene.n_channels != len(pred["channels"]):
            raise UsageError(f"--render {args.render}: {scene.n_channels} channels, the prediction has "
                             f"{len(pred['channels'])}")
    print(format_prediction(pred))
    if out is not None:
        _write_text(str(out), json.dumps(pred, indent=2) + "\n")
        print(f"wrote {out}")
    if image is not None:
        from model import prepare_render, render
        from model.imageio import atomic_path, write_exr

        medium = predicted_medium(comps, args.total_ml)
        img = np.asarray(render(prepare_render(scene), medium, np.ones(scene.n_channels)))
        with atomic_path(image) as tmp:
            write_exr(tmp, img, scene.channels, {"dilumen:content": f"predicted photograph: {pred['name']}"})
        print(f"wrote {image}")
    return EXIT_OK


def cmd_table(args) -> int:
    from model.estimates import load_estimate
    from reports.table import format_table, table_rows

    if not (math.isfinite(args.eta) and args.eta > 0):
        raise UsageError(f"--eta: must be a positive number, got {args.eta}")
    ests = [load_estimate(f, seed=args.seed + i) for i, f in enumerate(args.fits)]
    text = format_table(table_rows(ests, natural=args.natural, eta=args.eta), args.format, eta=args.eta)
    _emit(text, args.out)
    return EXIT_OK


def cmd_export(args) -> int:
    from model.estimates import load_estimate
    from reports.export import export_mitsuba, export_pbrt

    est = load_estimate(args.fit, seed=args.seed)
    if args.natural:
        est = est.natural()
    text = (export_mitsuba if args.format == "mitsuba" else export_pbrt)(est, units=args.units)
    _emit(text, args.out)
    return EXIT_OK



def cmd_series(args) -> int:
    import json

    from fit.series import SeriesMember, fit_series, plot_series
    from model.estimates import load_estimate
    from model.imageio import atomic_directory

    members = []
    for i, f in enumerate(args.fits):
        est = load_estimate(f, seed=args.seed + i)
        data = json.loads(Path(est.source).read_text()) if est.source.endswith(".json") else {}
        if "estimates" not in data or "phase" in data:
            raise UsageError(f"{f}: not a fit (series takes fit folders or fit.json files)")
        diag = data.get("diagnostics") or {}
        ms = {ch: d.get("multiple_scattering_fraction") for ch, d in diag.items() if isinstance(d, dict)}
        corrected = {ch: bool((d.get("multiple_scattering_correction") or {}).get("converged"))
                     for ch, d in diag.items() if isinstance(d, dict)}
        members.append(SeriesMember(est, ms, corrected))
    result = fit_series(members)
    result["software"] = f"dilumen {__version__}"
    with atomic_directory(args.out) as tmp:
        (tmp / "series.json").write_text(json.dumps(result, indent=2) + "\n")
        plot_series(result, tmp / "series.png")
    for ch in result["channels"]:
        nat, lin = result["natural"][ch], result["linearity"][ch]
        print(f"{ch}: natural sigma_s {nat['sigma_s']['value']:.4g} ± {nat['sigma_s']['std']:.2g}, "
              f"sigma_a {nat['sigma_a']['value']:.3g} ± {nat['sigma_a']['std']:.2g}, g {nat['g']['value']:.4f} ± "
              f"{nat['g']['std']:.2g} from {lin['members_used']} of {len(result['members'])} fits")
    for line in result["warnings"]:
        print(f"warning: {line}", file=sys.stderr)
    print(f"wrote {args.out}/series.json and series.png")
    return EXIT_OK


def cmd_report(args) -> int:
    from reports.report import build_report

    out = _output_path("--out", args.out, (".html", ".htm"))
    _write_text(str(out), build_report(args.fit))
    print(f"wrote {out}")
    return EXIT_OK


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dilumen", description="Scattering properties of liquids by dilution "
                     "(Narasimhan et al., SIGGRAPH 2006).")
    parser.add_argument("--version", action="version", version=f"dilumen {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("demo", help="the whole pipeline on built-in synthetic data")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic photographs")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("fit", help="sigma_a, sigma_s, g per channel from a measurement and its reference")
    p.add_argument("measurement", metavar="MEASUREMENT", help="measurement bundle or HDR EXR")
    p.add_argument("--reference", required=True, help="clear-water reference: bundle or HDR EXR")
    p.add_argument("--setup", required=True, help="setup file (TOML)")
    p.add_argument("--out", required=True, help="output folder (fit.json, model.exr, residual.exr)")
    p.add_argument("--variance", help="variance EXR of the measurement (when it is an EXR)")
    p.add_argument("--reference-variance", help="variance EXR of the reference (when it is an EXR)")
    p.add_argument("--volume-ml", type=float, help="material added, ml (then natural coefficients are reported)")
    p.add_argument("--total-ml", type=float, default=23000.0, help="total liquid, ml (default 23000)")
    p.add_argument("--model-error", type=float, default=0.01,
                   help="relative model-error floor added to each pixel's standard deviation (default 0.01)")
    p.add_argument("--multiple-scattering", choices=("correct", "check", "ignore"), default="check",
                   help="check (default): estimate the share multiple scattering adds to the glow at the fit, "
                   "warn above 5%%; correct: correct the model's glow by Monte Carlo at the estimate and refit "
                   "until it is consistent (minutes; the Monte Carlo noise enters the std); ignore: neither")
    # 64 pixels at 1024 paths costs what 128 at 256 did; on a 256-pixel photograph the correction's
    # noise per pixel had pulled sigma_s 3-6 % low at 128/256, and 64/1024 met the targets
    # (benchmarks/RESULTS.md, "A photograph wider than its correction image"); then 2048 (FIT_SPP)
    p.add_argument("--ms-spp", type=int, default=FIT_SPP,
                   help=f"Monte Carlo paths per pixel of each correction (default {FIT_SPP}), except where "
                   "multiple scattering dominates the glow (above 50 %%)")
    p.add_argument("--ms-dominant-spp", type=int, default=DOMINANT_SPP,
                   help="where multiple scattering dominates the glow, the corrections are --ms-dominant-batches "
                   f"batches of this many paths per pixel (default {DOMINANT_SPP})")
    p.add_argument("--ms-dominant-batches",
                   help="where multiple scattering dominates, the batches of each correction, the last repeated "
                   f"(default {DOMINANT_BATCHES}; 4,8,16,16,16 takes 0.6x the time, and left lowfat milk's "
                   "sigma_s up to 4.5 %% low)")
    p.add_argument("--ms-dominant-pool", type=int,
                   help="there, once converged on at least a sixth of this many batches, the next correction "
                   "has the batches that complete its map's pool to this many, and the fit stops once it holds them (default: the schedule's last two "
                   "corrections together, 96; 0: the whole schedule)")
    p.add_argument("--ms-size", type=int, default=64,
                   help="pixels across of the correction image, at most the photo's (default 64): a wider "
                   "photo gets a coarser correction, with less noise per pixel for the same paths")
    p.add_argument("--no-ms-check", dest="ms_check", action="store_false",
                   help="the same as --multiple-scattering ignore")
    p.add_argument("--mcmc", action="store_true", help="sample the posterior with emcee (chains in OUT/chains.h5; "
                   "an interrupted run resumes)")
    p.add_argument("--walkers", type=int, default=32, help="emcee walkers per channel (default 32)")
    p.add_argument("--steps", type=int, default=2000, help="emcee steps (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the Monte Carlo check and the draws")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("render", help="the model's noiseless photo of the tank (single scattering and the bulb)")
    p.add_argument("--setup", required=True, help="setup file (TOML)")
    p.add_argument("--sigma-a", required=True, help="absorption coefficient, 1/mm, per channel (comma-separated)")
    p.add_argument("--sigma-s", required=True, help="scattering coefficient, 1/mm, per channel")
    p.add_argument("--g", required=True, help="HG mean cosine, per channel, in (-1, 1)")
    p.add_argument("--source-radiance", default="1", help="bulb radiance in the water, per channel (default 1)")
    p.add_argument("--out", required=True, help="output OpenEXR file")
    p.add_argument("--preview", help="tone-mapped PNG preview")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("synth", help="synthetic reference and measurement (exposure stacks or HDR) with truth.json")
    p.add_argument("--setup", required=True, help="setup file (TOML)")
    p.add_argument("--material", help="a published material (see `dilumen materials`)")
    p.add_argument("--volume-ml", type=float, help="amount of the material, ml")
    p.add_argument("--total-ml", type=float, help="total liquid in the tank, ml (default 23000)")
    p.add_argument("--sigma-a", help="explicit absorption coefficient in the tank, 1/mm, per channel")
    p.add_argument("--sigma-s", help="explicit scattering coefficient in the tank, 1/mm, per channel")
    p.add_argument("--g", help="explicit HG mean cosine, per channel")
    p.add_argument("--source-radiance", default="1", help="bulb radiance in the water, per channel (default 1)")
    p.add_argument("--orders", default="all", help="1 (single scattering only) or all (default)")
    p.add_argument("--spp", type=int, default=64, help="Monte Carlo paths per pixel and channel (default 64)")
    p.add_argument("--stack", choices=("tiff", "jpeg", "none"), default="tiff",
                   help="16-bit linear TIFFs, 8-bit sRGB JPEGs, or none (HDR EXRs with variance)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--exposures", help="exposure times in s, comma-separated (default: planned from the scene)")
    p.add_argument("--stops", type=float, default=2.0, help="spacing of the planned bracket, stops (default 2)")
    p.add_argument("--frames", type=int, default=15, help="most frames in the planned bracket (default 15)")
    p.add_argument("--bit-depth", type=int, default=16, help="ADC bits (default 16)")
    p.add_argument("--gain", type=float, default=1.0, help="electrons per digital number (default 1)")
    p.add_argument("--full-well", type=float, default=40000.0, help="electrons (default 40000)")
    p.add_argument("--read-noise", type=float, default=3.0, help="electrons rms (default 3)")
    p.add_argument("--black-level", type=float, default=256.0, help="digital numbers (default 256)")
    p.add_argument("--sensitivity", type=float, default=2e8, help="electrons per radiance unit and second")
    p.add_argument("--vignetting", type=float, default=0.0, help="0 (off) to 1 (cos^4)")
    p.add_argument("--jitter", type=float, default=0.0, help="rms shift between frames, pixels (default 0)")
    p.add_argument("--glare", type=float, default=0.0, help="fraction of light in a lens-glare halo (default 0)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("measure", help="exposure stack → measurement bundle (radiance, variance, meta)")
    p.add_argument("stack", help="stack folder (or one HDR image)")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--response", choices=("linear", "srgb", "calibrate"),
                   help="camera response (default: stack.toml, else linear for >8-bit and srgb for 8-bit)")
    p.add_argument("--black-level", type=float, help="black level in the files' units (linear)")
    p.add_argument("--white-level", type=float, help="saturation level in the files' units (default: detected)")
    p.add_argument("--dark", help="a stack of dark frames with the same exposure times, subtracted")
    p.add_argument("--align", choices=("auto", "on", "off"), default="auto",
                   help="undo shifts between frames: when found (auto, default), always, never")
    p.add_argument("--response-from", help="reuse the response curve of another bundle (same camera)")
    p.add_argument("--variance", help="variance image for a single HDR input")
    p.set_defaults(func=cmd_measure)

    p = sub.add_parser("materials", help="the built-in database of published materials")
    p.add_argument("name", nargs="?", help="show one material (case-insensitive)")
    p.add_argument("--json", action="store_true", help="JSON instead of a table")
    p.set_defaults(func=cmd_materials)

    p = sub.add_parser("plan", help="how much material to add for the most accurate measurement")
    p.add_argument("--setup", required=True, help="setup file (TOML)")
    p.add_argument("--material", help="a material of the database (its natural coefficients)")
    p.add_argument("--guess", help="SIGMA_A,SIGMA_S,G: a guess of the natural coefficients (1/mm)")
    p.add_argument("--total-ml", type=float, default=23000.0, help="total liquid, ml (default 23000)")
    p.add_argument("--electrons", type=float, default=20000.0,
                   help="electrons per pixel in its best-exposed frame of the HDR bracket (default 20000)")
    p.add_argument("--ms-spp", type=int, default=128, help="Monte Carlo paths per pixel of the correction "
                   "rendered at every amount (of the multiple-scattering share for --fit single; default 128)")
    p.add_argument("--fit-ms-spp", type=int, default=FIT_SPP, help="paths per pixel of the corrections of the "
                   f"fit planned for (dilumen fit --ms-spp; default {FIT_SPP})")
    p.add_argument("--fit-ms-dominant-batches",
                   help=f"dilumen fit --ms-dominant-batches of the fit planned for (default {DOMINANT_BATCHES})")
    p.add_argument("--fit-ms-dominant-pool", type=int,
                   help="dilumen fit --ms-dominant-pool of the fit planned for, the batches its final map pools "
                   "(default: the schedule's last two corrections together, 96)")
    p.add_argument("--ms-size", type=int, default=64, help="pixels across of the correction image (dilumen fit "
                   "--ms-size; default 64)")
    p.add_argument("--refine", type=int, default=3, help="planned again as finalists, with --refine-spp paths: "
                   "this many amounts of least expected error, and the published one (default 3; 0: none)")
    p.add_argument("--refine-spp", type=int, default=1024,
                   help="paths per pixel of the finalists' corrections, in 32 batches (default 1024)")
    p.add_argument("--fit", choices=("corrected", "single"), default="corrected",
                   help="the fit the measurement will use: corrected (--multiple-scattering correct, the default) "
                        "or single (single scattering), which leaves the bias of multiple scattering in")
    p.add_argument("--photo-spp", type=int, help="plan for synthetic photographs rendered with this many Monte "
                   "Carlo paths per pixel (dilumen synth --spp): their render noise joins the camera's")
    p.add_argument("--model-error", type=float, default=0.01,
                   help="relative model-error floor of the fit planned for (dilumen fit --model-error; default 0.01)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="write the plan as JSON")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("predict", help="dilution and mixture predictions with uncertainty")
    p.add_argument("--add", action="append", metavar="NAME_OR_FIT:ML",
                   help="a database material or a fit (folder or fit.json) and its amount in ml; repeat for a blend")
    p.add_argument("--total-ml", type=float, default=23000.0, help="total liquid, ml (default 23000)")
    p.add_argument("--out", help="write the prediction as JSON (DESIGN.md, Predictions)")
    p.add_argument("--render", metavar="SETUP", help="render the predicted photograph of this setup (with --image)")
    p.add_argument("--image", metavar="FILE.exr", help="where to write the predicted photograph")
    p.add_argument("--seed", type=int, default=0, help="seed of the draws")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("table", help="material table (Table 1 of the paper) with BSSRDF quantities")
    p.add_argument("fits", nargs="+", metavar="FIT", help="fit folders, fit.json or prediction files, or materials")
    p.add_argument("--format", choices=("csv", "md", "latex", "json"), default="md")
    p.add_argument("--natural", action="store_true", help="natural (undiluted) concentration")
    p.add_argument("--eta", type=float, default=1.3, help="relative index for the dipole's Rd (default 1.3)")
    p.add_argument("--out", help="output file (default: print)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("export", help="renderer-ready medium: Mitsuba 3 or pbrt-v4")
    p.add_argument("fit", metavar="FIT_OR_MATERIAL", help="fit folder or fit.json, prediction, or a material name")
    p.add_argument("--format", choices=("mitsuba", "pbrt"), required=True)
    p.add_argument("--natural", action="store_true", help="natural (undiluted) concentration")
    p.add_argument("--units", choices=("mm", "m"), default="mm", help="scene length unit (default mm)")
    p.add_argument("--out", help="output file (default: print)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("series", help="joint fit of a dilution series, linearity check")
    p.add_argument("fits", nargs="+", metavar="FIT", help="fit folders or fit.json files (each with --volume-ml)")
    p.add_argument("--out", required=True, help="output folder (series.json, series.png)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_series)

    p = sub.add_parser("report", help="one HTML page with the images, residuals, profiles, posterior and warnings")
    p.add_argument("fit", metavar="FIT", help="fit folder (as dilumen fit --out wrote it)")
    p.add_argument("--out", required=True, help="FILE.html")
    p.set_defaults(func=cmd_report)
    return parser


def _enable_compilation_cache() -> None:
    """Keep JAX's compiled programs between runs (~/.cache/dilumen/jax; DILUMEN_JAX_CACHE=off disables)."""
    import os

    where = os.environ.get("DILUMEN_JAX_CACHE", str(Path.home() / ".cache" / "dilumen" / "jax"))
    if where.lower() in ("off", "0", "none", ""):
        return
    try:
        Path(where).mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv: list[str] | None = None) -> int:
    from model.errors import InputError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return EXIT_INPUT
        _enable_compilation_cache()
        return int(args.func(args) or EXIT_OK)
    except (UsageError, InputError) as e:
        print(f"dilumen: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("dilumen: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - an internal error: say so in one line, exit 1
        import os
        import traceback

        if os.environ.get("DILUMEN_DEBUG"):
            traceback.print_exc()
        print(f"dilumen: internal error: {type(e).__name__}: {e} (set DILUMEN_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL
