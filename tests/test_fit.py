"""The fit stage: the measurement model's derivatives, recovery of Monte Carlo truth (all
orders of scattering, not the fit's own model), fit.json, and bad input."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fit import to_theta
from fit.problem import predict_channel
from model import Medium, prepare_render, render_components
from model.bundle import write_bundle
from tests.conftest import make_scene, run_cli, write_setup


def test_channels_rendered_apart_equal_channels_rendered_together():
    """Regression: vmap across channels with different phase functions mis-evaluated the
    far glow on XLA:CPU (60 % off); channels are now rendered one after another."""
    scene = make_scene(**{"camera.resolution": [96, 96]})
    geom = prepare_render(scene)
    sa, ss, g = [1e-5, 2e-5, 3e-5], [2e-3, 1e-3, 3e-3], [0.5, 0.92, 0.2]
    glow, _ = render_components(geom, Medium.hg(sa, ss, g))
    for c in range(3):
        one, _ = render_components(geom, Medium.hg([sa[c]] * 3, [ss[c]] * 3, [g[c]] * 3))
        np.testing.assert_allclose(np.asarray(glow[..., c]), np.asarray(one[..., 0]), rtol=2e-5,
                                   atol=1e-6 * float(np.max(one)))


def test_model_gradient_matches_finite_differences():
    # Against central differences in float64 (in float32 the difference quotient of the sum
    # over 4096 pixels is rounding noise at the 0.3 % level in g: -0.31 % at h = 1e-3,
    # +0.21 % at 1e-4); the float32 gradient the fit uses against float64's.
    scene = make_scene(**{"camera.resolution": [64, 64]})
    n = 64 * 64
    rng = np.random.default_rng(0)
    reference = jnp.asarray(rng.uniform(0, 1e3, n))
    path = jnp.full(n, 120.0)
    theta = jnp.asarray(to_theta(2e-3, 0.9, 0.85, 1e6))
    grads = {}
    for dtype in (jnp.float32, jnp.float64):
        geom = prepare_render(scene, dtype=dtype)

        @jax.jit  # one program (run eagerly, each of the model's operations compiled on its own: 45 s)
        def f(t):
            return jnp.sum(predict_channel(geom, t, reference, path) * jnp.linspace(0.5, 1.5, n))

        grads[dtype] = np.asarray(jax.jit(jax.grad(f))(theta))
    for i in range(4):
        h = 1e-4
        e = np.zeros(4)
        e[i] = h
        fd = (float(f(theta + e)) - float(f(theta - e))) / (2 * h)
        assert grads[jnp.float64][i] == pytest.approx(fd, rel=1e-5, abs=1e-9 * abs(float(f(theta))))
    np.testing.assert_allclose(grads[jnp.float32], grads[jnp.float64], rtol=1e-4)


@pytest.fixture(scope="module")
def milk_mc(tmp_path_factory):
    """Lowfat milk at 0.3 ml in 23 l (multiple scattering ≈ 1–2 % of the glow), Monte
    Carlo with all orders (dilumen synth, HDR with its variance); a 96×96 tank."""
    from data_synthetic.synth import SynthOptions, synthesize
    from model.materials import find_material

    scene = make_scene(**{"camera.resolution": [96, 96]})
    mat = find_material("Lowfat Milk")
    folder = tmp_path_factory.mktemp("milk") / "synth"
    synthesize(folder, scene, mat.medium(0.3, 23000), 1e6, SynthOptions(spp=64, seed=2, stack="none", progress=False))
    sigma_a, sigma_s, g = mat.coefficients(0.3, 23000)
    truth = {"sigma_a": np.asarray(sigma_a), "sigma_s": np.asarray(sigma_s), "g": np.asarray(g)}
    return scene, folder, truth


@pytest.fixture(scope="module")
def milk_fit(milk_mc, tmp_path_factory):
    """`dilumen fit` of milk_mc: its output folder (the recovery and the report's tests)."""
    from dilumen.cli import main

    _, folder, _ = milk_mc
    out = tmp_path_factory.mktemp("milk_fit") / "fit"
    assert main(["fit", str(folder / "measurement"), "--reference", str(folder / "reference"), "--setup",
                 str(folder / "setup.toml"), "--out", str(out), "--volume-ml", "0.3", "--no-ms-check"]) == 0
    return out


def test_fit_recovers_monte_carlo_truth(milk_mc, milk_fit, tmp_path, capsys):
    scene, folder, truth = milk_mc
    out = milk_fit
    result = json.loads((out / "fit.json").read_text())
    for c, ch in enumerate(scene.channels):
        est = result["estimates"][ch]
        # The Monte Carlo image's own noise (64 paths per pixel) and its 1-2 % of multiple
        # scattering limit the accuracy here: σs within 3 standard deviations and 5 % (its
        # std below 5 %), g within 0.01. Multiple scattering widens the glow, which pulls g
        # low by ~0.005 at 1.8 % (channel B), more than g's std: the bias issue 7 corrects.
        v = est["sigma_s"]
        assert abs(v["value"] - truth["sigma_s"][c]) < 3 * v["std"], (ch, v, truth["sigma_s"][c])
        assert est["sigma_s"]["std"] < 0.05 * truth["sigma_s"][c]
        assert abs(est["sigma_s"]["value"] / truth["sigma_s"][c] - 1) < 0.05, (ch, est["sigma_s"])
        assert abs(est["g"]["value"] - truth["g"][c]) < 0.01, (ch, est["g"])
        lo, hi = est["sigma_a"]["ci90"]
        assert lo <= truth["sigma_a"][c] <= hi or truth["sigma_a"][c] < hi, ch
        nat = result["natural"][ch]["sigma_s"]["value"]
        assert nat == pytest.approx(est["sigma_s"]["value"] * 23000 / 0.3, rel=1e-9)
        assert result["diagnostics"][ch]["converged"]
        assert est["sigma_s"]["ci90"][0] < est["sigma_s"]["value"] < est["sigma_s"]["ci90"][1]
    # the folder later stages read: posterior draws agreeing with fit.json, the images
    draws = np.load(out / "posterior.npz")
    for ch in scene.channels:
        d = draws[ch]
        assert d.shape[1] == 3 and len(d) >= 1000
        assert np.std(d[:, 1]) == pytest.approx(result["estimates"][ch]["sigma_s"]["std"], rel=0.1)
    for name in ("measured.exr", "model.exr", "residual.exr"):
        assert (out / name).is_file()
    (tmp_path / "report").mkdir()
    rc, err = run_cli(capsys, "report", str(out), "--out", str(tmp_path / "report" / "r.html"))
    assert rc == 0, err
    check_report((tmp_path / "report" / "r.html").read_text(), result, n_channels=len(scene.channels))


def _browse_with_playwright(report, shot):
    """(console errors, [[complete, naturalWidth], ...]) in playwright's Chromium, or None."""
    try:
        from playwright import sync_api
    except ImportError:
        return None
    with sync_api.sync_playwright() as pw:
        try:
            browser = pw.chromium.launch()
        except Exception:  # no browser binary: playwright install chromium
            return None
        page = browser.new_page()
        errors = []
        page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(report.as_uri())
        sizes = page.eval_on_selector_all("img", "imgs => imgs.map(i => [i.complete, i.naturalWidth])")
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    return errors, sizes


def _browse_with_qt(report, shot):
    """The same in Qt WebEngine's Chromium (tests/qt_browser.py, its own process), or None."""
    import subprocess
    import sys

    try:
        import PyQt6.QtWebEngineWidgets  # noqa: F401
    except ImportError:
        return None
    script = Path(__file__).with_name("qt_browser.py")
    run = subprocess.run([sys.executable, str(script), str(report), str(shot)], capture_output=True, text=True,
                         timeout=120)
    lines = [line for line in run.stdout.splitlines() if line.startswith("{")]
    assert run.returncode == 0 and lines, run.stderr[-2000:]
    out = json.loads(lines[-1])
    assert out["loaded"]
    return out["errors"], out["images"]


def test_report_opens_in_a_headless_browser(milk_mc, milk_fit, tmp_path, capsys):
    """The report in a headless Chromium (playwright's, or Qt WebEngine's from PyPI): no
    console errors, every image decoded, a screenshot. Skipped only where neither is
    installed."""
    scene, _, _ = milk_mc
    out = milk_fit
    report = tmp_path / "report.html"
    rc, err = run_cli(capsys, "report", str(out), "--out", str(report))
    assert rc == 0, err
    shot = tmp_path / "report.png"
    seen = _browse_with_playwright(report, shot) or _browse_with_qt(report, shot)
    if seen is None:
        pytest.skip("no headless browser: pip install PyQt6-WebEngine (or playwright and its Chromium)")
    errors, sizes = seen
    assert not errors, errors
    assert len(sizes) == 3 + len(scene.channels) and all(done and width > 100 for done, width in sizes), sizes
    assert shot.stat().st_size > 10_000


def check_report(page: str, result: dict, n_channels: int) -> None:
    """The page parses, every embedded image decodes as a PNG, every warning is shown."""
    import base64
    import io
    from html.parser import HTMLParser

    import matplotlib.image

    class Collect(HTMLParser):
        def __init__(self):
            super().__init__()
            self.images, self.text = [], []

        def handle_starttag(self, tag, attrs):
            if tag == "img":
                self.images.append(dict(attrs))

        def handle_data(self, data):
            self.text.append(data)

    parser = Collect()
    parser.feed(page)
    parser.close()
    # measured/model, residuals, profiles, and one corner plot per channel
    assert len(parser.images) == 3 + n_channels
    for img in parser.images:
        src = img["src"]
        assert src.startswith("data:image/png;base64,") and img["alt"]
        pixels = matplotlib.image.imread(io.BytesIO(base64.b64decode(src.split(",", 1)[1])), format="png")
        assert pixels.ndim == 3 and min(pixels.shape[:2]) > 100 and np.ptp(pixels) > 0
    text = " ".join(parser.text)
    for w in result["warnings"]:
        assert w in text
    for ch in result["channels"]:
        assert f"{result['estimates'][ch]['sigma_s']['value']:.5g}" in text


def test_the_bulbs_transmittance_and_a_swapped_pair(milk_mc, milk_fit, tmp_path, capsys):
    """The bulb through the medium, Σ measurement / Σ reference over its core, lies between
    Beer–Lambert's exp(−σt L) (the glow in front of it adds light) and 1 (the glow's
    radiance cannot exceed the bulb's); photographs given the other way round come out
    above 1, and the fit says so."""
    from fit.lsq import bulb_transmittance
    from fit.problem import build_problem
    from model.bundle import read_bundle

    scene, folder, truth = milk_mc
    meas, ref = read_bundle(str(folder / "measurement")), read_bundle(str(folder / "reference"))
    problem = build_problem(scene, meas, ref)
    t, t_std = bulb_transmittance(problem)
    assert not problem.bulb_core.any()  # 96×96: the pixel the bulb covers most (fit.lsq.bulb_transmittance)
    path = float(np.max(problem.path))
    beer = np.exp(-(truth["sigma_a"] + truth["sigma_s"]) * path)
    assert np.all(t_std < 0.01) and np.all(beer - 3 * t_std < t) and np.all(t < 1), (t, t_std, beer)
    swapped, _ = bulb_transmittance(build_problem(scene, ref, meas))
    np.testing.assert_allclose(swapped, 1 / t, rtol=1e-9)
    # At 0.3 ml the bulb is dimmed by 2 %, within the drift allowed (fit.result.BULB_DRIFT):
    # the fit's warning is shown on a denser medium (σt 2.2e-3 /mm: T ≈ 0.8), the model's photos.
    geom = prepare_render(scene)
    names = {}
    for name, (sa, ss) in {"clear": (0.0, 0.0), "medium": (2e-4, 2e-3)}.items():
        glow, bulb = render_components(geom, Medium.hg([sa] * 3, [ss] * 3, [0.9] * 3))
        photo = np.asarray(glow + bulb, np.float64)
        names[name] = tmp_path / name
        write_bundle(names[name], photo, (1e-3 * photo) ** 2 + (1e-6 * photo.max()) ** 2, scene.channels, {})
    right, _ = bulb_transmittance(build_problem(scene, read_bundle(str(names["medium"])),
                                               read_bundle(str(names["clear"]))))
    assert np.all((0.7 < right) & (right < 0.9)), right
    out = tmp_path / "fit_swapped"
    rc, err = run_cli(capsys, "fit", str(names["clear"]), "--reference", str(names["medium"]), "--setup",
                      str(folder / "setup.toml"), "--no-ms-check", "--out", str(out))
    assert rc == 0, err
    result = json.loads((out / "fit.json").read_text())
    assert all(any(w.startswith(f"{ch}: the bulb is") and "swapped" in w for w in result["warnings"])
               for ch in scene.channels), result["warnings"]
    for c, ch in enumerate(scene.channels):
        assert result["diagnostics"][ch]["bulb_transmittance"]["value"] == pytest.approx(1 / right[c], rel=1e-6)
    # the right way round (milk_fit: the same Monte Carlo pair as above) no such warning
    ordinary = json.loads((milk_fit / "fit.json").read_text())
    assert not any("swapped" in w for w in ordinary["warnings"])
    for c, ch in enumerate(scene.channels):
        assert ordinary["diagnostics"][ch]["bulb_transmittance"]["value"] == pytest.approx(t[c], rel=1e-9)


def test_fit_bad_inputs_exit_2(milk_mc, tmp_path, capsys):
    scene, folder, _ = milk_mc
    setup = folder / "setup.toml"
    other = write_setup(tmp_path / "setup64.toml", **{"camera.resolution": [64, 64]})
    meas, ref = str(folder / "measurement"), str(folder / "reference")
    dark = tmp_path / "dark"
    write_bundle(dark, np.full((96, 96, 3), 1.0), np.ones((96, 96, 3)), scene.channels, {})
    zero = tmp_path / "zero.exr"
    from model.imageio import write_exr

    write_exr(zero, np.ones((96, 96, 3), np.float32), scene.channels, {})
    zero_var = tmp_path / "zero_var.exr"
    write_exr(zero_var, np.zeros((96, 96, 3), np.float32), scene.channels, {})
    # a black frame in one channel: noise about 0, no light (a lens cap, a wrong file)
    black = np.ones((96, 96, 3), np.float32)
    black[..., 1] = np.random.default_rng(0).normal(0.0, 1.0, (96, 96))
    write_exr(tmp_path / "black.exr", black, scene.channels, {})
    write_exr(tmp_path / "black_var.exr", np.ones((96, 96, 3), np.float32), scene.channels, {})
    cases = [
        (("fit", meas, "--reference", ref, "--setup", str(other)), "resolution"),
        (("fit", meas, "--reference", str(dark), "--setup", str(setup)), "no bulb"),
        (("fit", str(zero), "--variance", str(zero_var), "--reference", ref, "--setup", str(setup)), "zero or negative"),
        (("fit", str(tmp_path / "missing"), "--reference", ref, "--setup", str(setup)), "missing"),
        (("fit", str(tmp_path / "black.exr"), "--variance", str(tmp_path / "black_var.exr"), "--reference", ref,
          "--setup", str(setup)), "no light in channel G"),
        (("fit", meas, "--reference", ref, "--setup", str(setup), "--volume-ml", "-1"), "--volume-ml"),
    ]
    for argv, needle in cases:
        out = tmp_path / "out"
        rc, err = run_cli(capsys, *argv, "--out", str(out), "--no-ms-check")
        assert rc == 2 and needle in err and len(err.splitlines()) == 1, (argv, rc, err)
        assert not out.exists()


def test_fit_mcmc_on_the_command_line_resumes_its_chains(milk_mc, tmp_path, capsys):
    """`dilumen fit --mcmc`: emcee's summary beside the Laplace one, its diagnostics, the
    chains in OUT/chains.h5, a warning for chains too short to trust, and a run whose
    chains file is already there continuing from where it stopped."""
    import emcee

    scene, folder, _ = milk_mc
    argv = ("fit", str(folder / "measurement"), "--reference", str(folder / "reference"), "--setup",
            str(folder / "setup.toml"), "--no-ms-check", "--mcmc", "--walkers", "16", "--seed", "3")
    first = tmp_path / "first"
    rc, err = run_cli(capsys, *argv, "--steps", "150", "--out", str(first))
    assert rc == 0, err
    result = json.loads((first / "fit.json").read_text())
    assert result["method"] == "emcee"
    assert "shorter than 50 autocorrelation times" in err
    for ch in scene.channels:
        mc = result["diagnostics"][ch]["mcmc"]
        assert mc["walkers"] == 16 and mc["steps"] == 150 and mc["resumed_from_step"] == 0
        assert 0.15 <= mc["acceptance_fraction"] <= 0.75 and mc["burn_in"] >= 1 and mc["thin"] >= 1
        assert len(mc["autocorrelation_time"]) == 5 and mc["surrogate_max_abs_dloglike"] < 0.5
        est, lap = result["estimates"][ch], result["laplace"][ch]
        for key in ("sigma_s", "g"):  # a short chain, but the same posterior (its std only roughly:
            # 150 steps of 16 walkers from the Laplace ball put it at 0.65-1.1x, and its mean
            # up to 0.56 std from the mode; test_mcmc.py's 1000-step chains check both closer)
            assert abs(est[key]["value"] - lap[key]["value"]) < 0.75 * lap[key]["std"], (ch, key)
            assert 0.5 < est[key]["std"] / lap[key]["std"] < 2.0, (ch, key, est[key]["std"], lap[key]["std"])
        assert emcee.backends.HDFBackend(str(first / "chains.h5"), name=ch, read_only=True).iteration == 150
    assert not (tmp_path / ".first.chains.h5").exists()
    # An interrupted run leaves its chains beside --out; the next run continues them.
    second = tmp_path / "second"
    import shutil

    shutil.copy(first / "chains.h5", tmp_path / ".second.chains.h5")
    rc, err = run_cli(capsys, *argv, "--steps", "250", "--out", str(second))
    assert rc == 0, err
    result = json.loads((second / "fit.json").read_text())
    for ch in scene.channels:
        mc = result["diagnostics"][ch]["mcmc"]
        assert mc["resumed_from_step"] == 150 and mc["steps"] == 250
    rc, err = run_cli(capsys, *argv, "--walkers", "4", "--out", str(tmp_path / "bad"))
    assert rc == 2 and "--walkers" in err and len(err.splitlines()) == 1 and not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_fit_of_a_monte_carlo_blend_agrees_with_predict(tmp_path, capsys):
    """Issue 6: espresso and lowfat milk stirred into the tank, rendered with all orders of
    scattering (a two-lobe phase function, multiple scattering ≈ 1-2 % of the glow), fitted
    with one HG lobe per channel; `dilumen predict` of the recipe lies inside the fit's 90 %
    intervals of σs, g and σt. σt is only loosely pinned at this dilution (3-4 % attenuation
    of the bulb over 125 mm); before the glow had its own extinction (fit.problem.predict_q)
    the glow's fall-off pulled it 3.7 std low in channel B."""
    from data_synthetic.synth import SynthOptions, synthesize
    from model.estimates import load_estimate
    from reports.predict import Component, predict, predicted_medium

    scene = make_scene(**{"camera.resolution": [96, 96]})
    recipe = [("Espresso", 0.25), ("Lowfat Milk", 0.15)]
    comps = [Component(load_estimate(name), ml) for name, ml in recipe]
    medium = predicted_medium(comps, 23000.0)
    assert medium.lobe_g.shape == (3, 2)
    folder = tmp_path / "synth"
    truth = synthesize(folder, scene, medium, 1e6, SynthOptions(spp=64, seed=4, stack="none", progress=False))
    ms = [truth["render"]["glow"][ch]["multiple_scattering_fraction"] for ch in scene.channels]
    assert max(ms) < 0.03, ms
    out = tmp_path / "fit"
    rc, err = run_cli(capsys, "fit", str(folder / "measurement"), "--reference", str(folder / "reference"),
                      "--setup", str(folder / "setup.toml"), "--out", str(out), "--no-ms-check")
    assert rc == 0, err
    fit = json.loads((out / "fit.json").read_text())
    pred_file = tmp_path / "pred.json"
    rc, err = run_cli(capsys, "predict", *[a for name, ml in recipe for a in ("--add", f"{name}:{ml}")],
                      "--total-ml", "23000", "--out", str(pred_file))
    assert rc == 0, err
    pred = json.loads(pred_file.read_text())
    api = predict(comps, 23000.0)["estimates"]
    for ch in scene.channels:
        for key in ("sigma_a", "sigma_s", "g"):
            assert pred["estimates"][ch][key]["value"] == pytest.approx(api[ch][key]["value"], rel=1e-12)
    for ch in scene.channels:
        est, want = fit["estimates"][ch], pred["estimates"][ch]
        for key in ("sigma_s", "g", "sigma_t"):
            lo, hi = est[key]["ci90"]
            assert lo <= want[key]["value"] <= hi, (ch, key, est[key], want[key]["value"])
        # within 3 % or two of its std (R's σs has a std of 3.1 % at 64 paths per pixel:
        # -2.6 % with the model's former pixel sampling, -3.4 % with the box means now)
        sigma_s = want["sigma_s"]["value"]
        assert abs(est["sigma_s"]["value"] / sigma_s - 1) < max(0.03, 2.0 * est["sigma_s"]["std"] / sigma_s)
        assert abs(est["g"]["value"] - want["g"]["value"]) < 0.01


def test_build_problem_leaves_its_bundles_unchanged():
    """The problem zeroes the reference where clear water was dark; on copies, not on the
    caller's arrays (it once wrote zero variances into the caller's reference, which a
    second build_problem of the same bundles then refused)."""
    from data_synthetic.synth import ModelImagePairs
    from fit import build_problem

    scene = make_scene(**{"camera.resolution": [32, 32]})
    geom = prepare_render(scene)
    ref, meas = ModelImagePairs(scene, Medium.hg(np.full(3, 2e-5), np.full(3, 2e-3), np.full(3, 0.9)), 1e5,
                                geom=geom).draw(np.random.default_rng(0))
    far = np.hypot(*np.mgrid[0:32, 0:32] - 15.5) > 8
    ref.radiance[far] = 0.0  # dark in clear water: invalid, and not because it clipped
    ref.variance[far] = np.inf
    before = [a.copy() for a in (meas.radiance, meas.variance, ref.radiance, ref.variance)]
    first = build_problem(scene, meas, ref, geom=geom)
    for a, b in zip(before, (meas.radiance, meas.variance, ref.radiance, ref.variance)):
        np.testing.assert_array_equal(a, b)
    again = build_problem(scene, meas, ref, geom=geom)
    assert np.all(first.var_reference[:, far.ravel()] == 0.0)
    np.testing.assert_array_equal(first.var_reference, again.var_reference)


def test_bulb_attenuation_is_beer_lambert_through_the_bulbs_core():
    """fit.lsq.bulb_attenuation: −log T / L over the bulb's core pixels; in a medium that only
    absorbs the bulb's light is attenuated by exp(−σa L) exactly, and a bulb that covers no
    pixel wholly gives NaN (the fit then needs other handles on σt)."""
    from fit import build_problem
    from fit.lsq import bulb_attenuation
    from fit.plan import _photos

    sigma_a = np.array([1e-3, 2e-3, 4e-3])
    medium = Medium.hg(sigma_a, np.zeros(3), np.full(3, 0.9))
    for size, has_core in ((128, True), (64, False)):
        scene = make_scene(**{"camera.resolution": [size, size]})
        geom = prepare_render(scene)
        ref, meas = _photos(scene, geom, medium, 20000.0)
        problem = build_problem(scene, meas, ref, geom=geom)
        assert bool(problem.bulb_core.any()) == has_core
        got = bulb_attenuation(problem)
        if has_core:
            # the core pixels' paths differ from the centre's by ~1e-5
            np.testing.assert_allclose(got, sigma_a, rtol=1e-4)
        else:
            assert np.all(np.isnan(got))


def _camera_problem(pixels: int):
    """The fit problem of camera photographs (fit.plan's, no render noise) of a medium with
    σa 4e-3, σs 6e-3 /mm, g 0.9 on a square camera, and the model and the bulb light's
    transmittance at the truth."""
    from fit import build_problem
    from fit.lsq import _model_at
    from fit.plan import _photos, _truth_q

    scene = make_scene(**{"camera.resolution": [pixels, pixels]})
    geom = prepare_render(scene)
    medium = Medium.hg(np.full(3, 4e-3), np.full(3, 6e-3), np.full(3, 0.9))
    ref, meas = _photos(scene, geom, medium, 20000.0)
    problem = build_problem(scene, meas, ref, geom=geom)
    model, t = _model_at(problem, _truth_q(problem, medium))
    return problem, model, t


def test_excess_noise_of_the_bulbs_pixels_is_the_glows():
    """fit.lsq.estimate_excess_noise: the noise the residuals show beyond the stated variance
    is the glow's (a Monte Carlo photo's render noise, speckle), so the bulb's partly covered
    pixels get the relative excess of the glow around them times their own glow, not their
    own residuals — those are σt's evidence (the light the bulb sends through the water has
    the camera's noise alone). Estimated from them, a 5 % misfit at the bulb, which a wrong
    σt leaves, was taken for noise and weighed out (espresso at 18.5 ml: σt 4.4 % low)."""
    from fit.lsq import estimate_excess_noise, stated_variance

    problem, model, t = _camera_problem(64)
    glow = model - t * problem.reference
    var = stated_variance(problem, model, t)
    bulb = np.asarray(problem.geom.bulb_coverage).ravel() > 0
    assert 0 < bulb.sum() < 16 and not problem.bulb_core.any()  # a bulb of partly covered pixels only
    excess = 0.0025  # the glow's relative excess variance: 5 % noise per pixel beyond the stated
    signs = np.where(np.random.default_rng(1).random(model.shape) < 0.5, -1.0, 1.0)
    residual = signs * np.sqrt(var + excess * glow**2)
    residual[:, bulb] = -0.05 * model[:, bulb]  # a misfit at the bulb, not noise
    got = estimate_excess_noise(problem, residual, var, model, glow=glow)
    on_bulb = problem.mask & bulb[None]
    np.testing.assert_allclose(got[on_bulb] / glow[on_bulb] ** 2, excess, rtol=0.02)
    # without the glow the bulb's misfit is read as its noise (the estimate before), and
    # elsewhere the two agree: the glow's pixels keep their neighbours' excess
    old = estimate_excess_noise(problem, residual, var, model)
    assert np.all(old[on_bulb] > 4 * got[on_bulb])
    np.testing.assert_array_equal(got[:, ~bulb], old[:, ~bulb])
    far = problem.mask & ~bulb[None] & (glow > 0)
    assert np.median(got[far] / glow[far] ** 2) == pytest.approx(excess, rel=0.3)


def test_a_pixels_weight_does_not_depend_on_its_own_noise():
    """fit.lsq.local_mean leaves the pixel itself out: the stated variance (the merge's,
    averaged over pixels of like level) and the excess noise (from the residuals) that weigh
    a pixel do not change with its own value, while its neighbours' do. With the pixel in,
    1/49-1/81 of its weight followed its own noise, which under a Monte Carlo photograph's
    upward-skewed noise down-weighted the pixels that came out high: espresso at 8 ml,
    64×64, six photographs fitted with a correction rendered at the truth, σt came out
    +0.9/+1.1/+0.6 % with each photograph's own weights (±0.2-0.3 %), +0.3/+0.5/+0.1 %
    without it, and −0.1/+0.1/−0.3 % with another photograph's weights. A gross outlier
    (beyond fit.lsq.OUTLIER_Z std) is weighed by its own residual instead."""
    import dataclasses

    from fit.lsq import estimate_excess_noise, local_mean, stated_variance

    problem, model, t = _camera_problem(48)
    rng = np.random.default_rng(3)
    residual = rng.gamma(0.25, 1.0, model.shape) - 0.25  # skewed, like rare bright paths
    residual *= 0.05 * (model - t * problem.reference) / np.sqrt(0.25)
    var = stated_variance(problem, model, t)
    excess = estimate_excess_noise(problem, residual, var, model)
    # a pixel of the glow, well inside the mask: its own noise ten times larger
    h, w = problem.shape
    pix = (h // 2 + 8) * w + w // 2 + 8
    assert problem.mask[:, pix].all()
    bumped = residual.copy()
    bumped[:, pix] *= 10.0
    var_bumped = problem.var_measurement.copy()
    var_bumped[:, pix] *= 100.0
    excess_b = estimate_excess_noise(problem, bumped, var, model)
    var_b = stated_variance(dataclasses.replace(problem, var_measurement=var_bumped), model, t)
    np.testing.assert_allclose(excess_b[:, pix], excess[:, pix], rtol=1e-12)
    np.testing.assert_allclose(var_b[:, pix], var[:, pix], rtol=1e-12)
    for side in (pix - 1, pix + 1, pix - w, pix + w):  # its neighbours see it
        assert np.all(excess_b[:, side] > excess[:, side]) and np.all(var_b[:, side] > var[:, side])
    # a gross outlier, 100 std of its neighbours' noise: its own residual sets its variance
    gross = residual.copy()
    gross[:, pix] = 100.0 * np.sqrt(var[:, pix] + excess[:, pix])
    np.testing.assert_allclose(estimate_excess_noise(problem, gross, var, model)[:, pix],
                               gross[:, pix] ** 2 - var[:, pix], rtol=1e-9)
    # a mean over the neighbours: a constant stays itself, and so does a pixel without any
    flat = local_mean(np.full(model.shape, 2.5), model, problem.mask, problem.shape)
    np.testing.assert_allclose(flat[problem.mask], 2.5)
    lone = np.zeros_like(problem.mask)
    lone[:, pix] = True
    np.testing.assert_allclose(local_mean(bumped, model, lone, problem.shape)[:, pix], bumped[:, pix])
