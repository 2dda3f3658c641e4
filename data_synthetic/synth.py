"""Synthetic measurements: clear-water reference and measurement of a medium, as the
camera would record them, with the truth beside them.

The radiance images come from the Monte Carlo renderer (all orders of scattering by
default), never from the model the fit uses; the camera simulator turns them into
exposure stacks (or they are written as HDR EXRs with their Monte Carlo variance).
Layout (DESIGN.md): ``DIR/reference/``, ``DIR/measurement/``, ``DIR/truth.json``, a copy
of the setup as ``DIR/setup.toml``, and for stacks the true radiance images the camera
saw, ``DIR/truth/{reference,measurement}.exr`` (with their Monte Carlo variance).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model import Medium, Scene, scene_to_toml
from model.imageio import atomic_directory, write_exr

from .camera import SensorModel, plan_exposures, simulate_stack, write_stack
from .montecarlo import MCResult, MCSettings, render_mc

__all__ = ["SynthOptions", "synthesize", "estimates_dict", "ModelImagePairs"]


@dataclass(frozen=True)
class SynthOptions:
    spp: int = 64
    max_order: int | None = None
    seed: int = 0
    stack: str = "tiff"  # tiff | jpeg | none
    sensor: SensorModel = SensorModel()
    stops: float = 2.0
    max_frames: int = 15
    exposures: tuple[float, ...] | None = None
    progress: bool = True


def estimates_dict(channels, sigma_a, sigma_s, g) -> dict:
    """Per channel {sigma_a, sigma_s, sigma_t, g} (plain floats), the layout of fit.json's values."""
    return {ch: {"sigma_a": float(sigma_a[i]), "sigma_s": float(sigma_s[i]),
                 "sigma_t": float(sigma_a[i] + sigma_s[i]), "g": float(g[i])} for i, ch in enumerate(channels)}


def _write_hdr(folder: Path, result: MCResult, channels) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_exr(folder / "radiance.exr", result.image, channels, {"dilumen:content": "radiance"})
    write_exr(folder / "variance.exr", variance_floor(result.image, hdr_variance(result)), channels,
              {"dilumen:content": "Monte Carlo variance"})


def hdr_variance(result: MCResult) -> np.ndarray:
    """The variance of a Monte Carlo image as the fit should see it.

    Camera paths start at low-discrepancy points of each pixel (data_synthetic.montecarlo),
    so the part of a pixel the bulb covers is integrated with an error ~ B/N (B the
    bulb's level, N paths per pixel), far below the iid sample variance p(1−p)B²/N that
    the per-pixel variance of the paths reports for it. The unscattered light is
    otherwise deterministic, so: the glow's sample variance, plus (B/N)² where the bulb
    covers a pixel partly."""
    direct = np.asarray(result.direct, np.float64)
    top = np.max(direct, axis=(0, 1), keepdims=True)
    n = result.spp
    partial = (direct > 0) & (direct < 0.999 * top)
    return np.asarray(result.glow_variance, np.float64) + np.where(partial, (top / max(n, 1.0)) ** 2, 0.0)


def variance_floor(image, variance, relative: float = 1e-4, absolute: float = 1e-8) -> np.ndarray:
    """Monte Carlo variance with a floor, so that pixels every path agreed on (outside the
    tank, inside the bulb, the dark water of the reference) carry a positive variance as a
    bundle requires: at least (10⁻⁴ · value)² and (10⁻⁸ · the channel's maximum)², both far
    below any noise a camera has. (A floor tied to the channel's largest variances instead
    would give the reference's empty pixels the noise of the bulb's rim.)"""
    image = np.asarray(image, np.float64)
    variance = np.asarray(variance, np.float64)
    top = np.max(np.abs(image), axis=(0, 1), keepdims=True)
    return np.maximum(np.maximum(variance, (relative * image) ** 2), np.maximum((absolute * top) ** 2, 1e-300))


def synthesize(out: str | Path, scene: Scene, medium: Medium, source_radiance=1.0, options: SynthOptions | None = None,
               material: dict | None = None, concentration: dict | None = None, natural: dict | None = None) -> dict:
    """Render and write a synthetic reference/measurement pair; returns the truth dict.

    Parameters
    ----------
    out : folder to create (replaced atomically if it exists)
    scene, medium, source_radiance : what to render (the medium's coefficients in the tank)
    options : SynthOptions
    material, concentration, natural : provenance recorded in truth.json
    """
    opt = options or SynthOptions()
    channels = scene.channels
    c = medium.n_channels
    radiance = np.broadcast_to(np.asarray(source_radiance, float), (c,))
    mc = MCSettings(spp=opt.spp, max_order=opt.max_order, seed=opt.seed, progress=opt.progress)
    clear = Medium.hg(np.zeros(c), np.zeros(c), np.zeros(c))
    # The same seed and paths per pixel as the measurement: camera paths then start at the
    # same points of each pixel, so the bulb covers the pixels alike in both images, as it
    # does for a real sensor that did not move between the photos. (Other seeds would add
    # Monte Carlo noise to the bulb's partial pixels that no camera has and that the
    # camera's noise model in the merged stack cannot know about.)
    reference = render_mc(scene, clear, radiance, MCSettings(spp=opt.spp, seed=opt.seed, progress=opt.progress))
    measurement = render_mc(scene, medium, radiance, mc)
    glow_all = measurement.glow.sum(axis=(0, 1))
    glow_single = measurement.single.sum(axis=(0, 1))
    ms_fraction = measurement.multiple_scattering_fraction
    truth = {
        "software": "dilumen",
        "kind": "synthetic",
        "channels": list(channels),
        "units": "1/mm",
        "material": material,
        "concentration": concentration,
        "tank": estimates_dict(channels, np.asarray(medium.sigma_a), np.asarray(medium.sigma_s),
                               np.asarray(medium.g)),
        "phase": {ch: [{"weight": float(w), "g": float(g)} for w, g in
                       zip(np.asarray(medium.lobe_weights)[i], np.asarray(medium.lobe_g)[i])]
                  for i, ch in enumerate(channels)},
        "natural": natural,
        "source_radiance": [float(v) for v in radiance],
        "render": {
            "renderer": "data_synthetic.montecarlo",
            "max_order": opt.max_order,
            "spp": opt.spp,
            "seed": opt.seed,
            "paths": measurement.paths,
            "seconds": round(measurement.seconds, 2),
            "glow": {ch: {"all_orders": float(glow_all[i]) if opt.max_order is None else None,
                          "single": float(glow_single[i]),
                          "multiple_scattering_fraction": (float(ms_fraction[i])
                                                           if opt.max_order is None and glow_single[i] > 0 else None)}
                     for i, ch in enumerate(channels)},
        },
        "camera": None,
    }
    with atomic_directory(out) as tmp:
        (tmp / "setup.toml").write_text(scene_to_toml(scene))
        if opt.stack == "none":
            _write_hdr(tmp / "reference", reference, channels)
            _write_hdr(tmp / "measurement", measurement, channels)
        else:
            exposures = list(opt.exposures) if opt.exposures else plan_exposures(
                np.maximum(reference.image, measurement.image), opt.sensor, opt.stops, opt.max_frames)
            focal_px = scene.camera.focal_length / scene.camera.pixel_pitch
            stacks = {}
            for name, res, seed in (("reference", reference, opt.seed + 11), ("measurement", measurement,
                                                                              opt.seed + 12)):
                st = simulate_stack(res.image, exposures, opt.sensor, seed, focal_px)
                write_stack(tmp / name, st, channels, opt.stack)
                stacks[name] = [list(s) for s in st.shifts]
            for name, res in (("reference", reference), ("measurement", measurement)):
                (tmp / "truth").mkdir(exist_ok=True)
                write_exr(tmp / "truth" / f"{name}.exr", res.image, channels, {"dilumen:content": "radiance"})
                write_exr(tmp / "truth" / f"{name}_variance.exr", res.variance, channels,
                          {"dilumen:content": "Monte Carlo variance"})
            truth["camera"] = {"format": opt.stack, "exposures": exposures, "sensor": opt.sensor.to_dict(),
                               "frame_shifts_px": stacks,
                               "radiance_to_electrons": "electrons = sensitivity * radiance * exposure"}
        (tmp / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    return truth


class ModelImagePairs:
    """Clear-water reference and measurement rendered by the fit's own model, plus Gaussian
    noise of variance rel²·(|value|·max·10⁻³ + (10⁻⁴·max)²) (shot noise and a floor).

    For testing error bars only — how often intervals hold the truth, the scatter of
    estimates against the Cramér–Rao bound — never accuracy: fitting the model's own images
    is the inverse crime. Such images have no bulb-flux error, so fit them with
    ``build_problem(..., flux_accuracy=0)``."""

    def __init__(self, scene: Scene, medium: Medium, radiance: float, rel_noise: float = 0.01, geom=None):
        from model import prepare_render, render_components

        self.scene = scene
        self.geom = geom if geom is not None else prepare_render(scene)
        c = scene.n_channels
        clear = render_components(self.geom, Medium.hg(np.zeros(c), np.zeros(c), np.zeros(c)), radiance)
        medium_images = render_components(self.geom, medium, radiance)
        self.images = [np.asarray(glow + bulb, np.float64) for glow, bulb in (clear, medium_images)]
        self.variances = []
        for img in self.images:
            top = img.max(axis=(0, 1))
            self.variances.append(rel_noise**2 * (np.abs(img) * top * 1e-3 + (1e-4 * top) ** 2))

    def draw(self, rng: np.random.Generator) -> list:
        """[reference, measurement] Bundles with a fresh noise draw."""
        from model.bundle import Bundle

        return [Bundle(radiance=img + rng.standard_normal(img.shape) * np.sqrt(var), variance=var,
                       channels=tuple(self.scene.channels)) for img, var in zip(self.images, self.variances)]
