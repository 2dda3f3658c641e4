"""The ``dilumen`` command line: thin wrappers that parse options and call the stages.

Exit status (DESIGN.md): 0 on success, 2 on bad input or usage — one line on stderr
naming the file, key, option or value — and 1 on an internal error.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from . import __version__

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT = 0, 1, 2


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
    """Render the default setup with a dilute milk-like medium: EXR and a PNG preview."""
    import numpy as np

    from model import Medium, default_scene, prepare_render, render, scene_to_toml
    from model.imageio import atomic_directory, write_exr, write_preview

    scene = default_scene()
    # Lowfat milk of Narasimhan et al. (2006), 2 ml in 23 l (natural σs, σa in 1/mm).
    c = 2.0 / 23000.0
    medium = Medium.hg(
        np.array([0.00287, 0.00575, 0.0115]) * c, np.array([13.1157, 15.4445, 17.9572]) * c, [0.932, 0.902, 0.859]
    )
    image = np.asarray(render(prepare_render(scene), medium))
    with atomic_directory(args.out) as tmp:
        (tmp / "setup.toml").write_text(scene_to_toml(scene))
        write_exr(tmp / "render.exr", image, scene.channels, {"dilumen:version": __version__}, )
        write_preview(tmp / "render.png", image)
    print(f"rendered lowfat milk, 2 ml in 23 l, in the default tank: {args.out}/render.exr, {args.out}/render.png")
    return EXIT_OK


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dilumen", description="Scattering properties of liquids by dilution "
                     "(Narasimhan et al., SIGGRAPH 2006).")
    parser.add_argument("--version", action="version", version=f"dilumen {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("demo", help="the whole pipeline on built-in synthetic data")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("render", help="the model's noiseless photo of the tank (single scattering and the bulb)")
    p.add_argument("--setup", required=True, help="setup file (TOML)")
    p.add_argument("--sigma-a", required=True, help="absorption coefficient, 1/mm, per channel (comma-separated)")
    p.add_argument("--sigma-s", required=True, help="scattering coefficient, 1/mm, per channel")
    p.add_argument("--g", required=True, help="HG mean cosine, per channel, in (-1, 1)")
    p.add_argument("--source-radiance", default="1", help="bulb radiance in the water, per channel (default 1)")
    p.add_argument("--out", required=True, help="output OpenEXR file")
    p.add_argument("--preview", help="tone-mapped PNG preview")
    p.set_defaults(func=cmd_render)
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
