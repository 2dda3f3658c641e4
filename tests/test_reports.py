"""Media algebra, predictions, tables, BSSRDF quantities and renderer exports (issue 6)."""

import json
import math
import re

import numpy as np
import pytest
from scipy import integrate

from dilumen.cli import main
from model import Medium, phase_hg
from model.estimates import load_estimate
from model.materials import find_material
from model.media import dilute_medium, mix, reduce_to_hg
from reports.export import export_mitsuba, export_pbrt
from reports.predict import Component, predict
from reports.quantities import bssrdf_quantities, fresnel_diffuse_reflectance
from reports.table import format_table, read_table, table_rows
from tests.conftest import write_setup


def fake_fit(folder, values, stds, volume_ml=2.0, total_ml=23000.0, corr=0.0, name="sample"):
    """A fit.json as `dilumen fit` writes it (values/stds: (3, 3) of sigma_a, sigma_s, g per channel)."""
    folder.mkdir(parents=True, exist_ok=True)
    est, cov = {}, {}
    for c, ch in enumerate("RGB"):
        v, s = values[c], stds[c]
        est[ch] = {k: {"value": v[i], "std": s[i], "ci90": [v[i] - 1.645 * s[i], v[i] + 1.645 * s[i]]}
                   for i, k in enumerate(("sigma_a", "sigma_s", "g"))}
        est[ch]["sigma_t"] = {"value": v[0] + v[1], "std": math.hypot(s[0], s[1]), "ci90": [0, 1]}
        m = np.diag(np.square(s))
        m[0, 1] = m[1, 0] = corr * s[0] * s[1]
        cov[ch] = {"params": ["sigma_a", "sigma_s", "g"], "matrix": m.tolist()}
    data = {"units": "1/mm", "channels": ["R", "G", "B"], "name": name,
            "concentration": {"volume_ml": volume_ml, "total_ml": total_ml}, "estimates": est, "covariance": cov}
    (folder / "fit.json").write_text(json.dumps(data))
    return folder


# ------------------------------------------------------------------ media algebra


def test_mixture_phase_is_the_scattering_weighted_sum_of_the_components():
    a = Medium.hg([1e-3, 2e-3], [0.5, 0.2], [0.9, 0.8])
    b = Medium.hg([5e-3, 1e-3], [0.1, 0.4], [0.3, -0.2])
    fa, fb = 0.01, 0.03
    m = mix([a, b], [fa, fb])
    np.testing.assert_allclose(m.sigma_a, fa * a.sigma_a + fb * b.sigma_a, rtol=1e-12)
    np.testing.assert_allclose(m.sigma_s, fa * a.sigma_s + fb * b.sigma_s, rtol=1e-12)
    mu = np.linspace(-1, 1, 401)
    for c in range(2):
        want = (fa * a.sigma_s[c] * phase_hg(mu, a.lobe_g[c, 0]) + fb * b.sigma_s[c] * phase_hg(mu, b.lobe_g[c, 0]))
        want = want / (fa * a.sigma_s[c] + fb * b.sigma_s[c])
        got = np.sum(np.asarray(m.lobe_weights[c])[:, None] * np.asarray(phase_hg(mu[None], m.lobe_g[c][:, None])),
                     axis=0)
        np.testing.assert_allclose(got, want, rtol=1e-10)
        # the mean cosine of the mixture, by quadrature of the phase function (normalised: 2π∫p dμ = 1)
        w_c, g_c = np.asarray(m.lobe_weights[c]), np.asarray(m.lobe_g[c])

        def p(x):
            return float(np.sum(w_c * np.asarray(phase_hg(x, g_c))))

        norm = 2 * np.pi * integrate.quad(p, -1, 1, points=[0.9, 0.99], limit=200)[0]
        g_quad = 2 * np.pi * integrate.quad(lambda x: x * p(x), -1, 1, points=[0.9, 0.99], limit=200)[0]
        assert norm == pytest.approx(1.0, abs=1e-6)
        assert float(m.g[c]) == pytest.approx(g_quad, abs=1e-6)
    r = reduce_to_hg(m)
    np.testing.assert_allclose(r.sigma_s * (1 - r.g), m.sigma_s * (1 - m.g), rtol=1e-12)
    d = dilute_medium(a, 0.25)
    np.testing.assert_allclose(d.sigma_s, 0.25 * a.sigma_s) and np.testing.assert_allclose(d.g, a.g)


def test_mixture_rejects_fractions_above_one():
    a = Medium.hg(0.0, 1.0, 0.5)
    with pytest.raises(ValueError, match="fractions"):
        mix([a, a], [0.7, 0.6])


# ------------------------------------------------------------------ predictions


def test_dilution_prediction_scales_value_and_std(tmp_path):
    values = np.array([[1e-5, 1e-3, 0.9], [2e-5, 1.2e-3, 0.88], [3e-5, 1.4e-3, 0.86]])
    stds = np.array([[2e-6, 1e-5, 0.002]] * 3)
    fit = load_estimate(str(fake_fit(tmp_path / "f", values, stds, volume_ml=2.0)), seed=1)
    pred = predict([Component(fit, 10.0)], 23000.0)  # five times the amount measured
    for c, ch in enumerate("RGB"):
        e = pred["estimates"][ch]
        assert e["sigma_s"]["value"] == pytest.approx(5 * values[c, 1], rel=2e-3)
        assert e["sigma_s"]["std"] == pytest.approx(5 * stds[c, 1], rel=0.05)
        assert e["g"]["value"] == pytest.approx(values[c, 2], abs=1e-9)
        assert e["g"]["std"] == pytest.approx(stds[c, 2], rel=0.05)
        assert pred["phase"][ch] == [{"weight": 1.0, "g": pytest.approx(values[c, 2]), "material": "sample"}]


def test_mixture_prediction_propagates_independent_uncertainties(tmp_path):
    va = np.array([[1e-5, 1e-3, 0.9]] * 3)
    vb = np.array([[4e-5, 5e-4, 0.5]] * 3)
    sa = np.array([[2e-6, 2e-5, 0.004]] * 3)
    sb = np.array([[3e-6, 1e-5, 0.01]] * 3)
    a = load_estimate(str(fake_fit(tmp_path / "a", va, sa, volume_ml=2.0, corr=-0.5)), seed=1)
    b = load_estimate(str(fake_fit(tmp_path / "b", vb, sb, volume_ml=4.0)), seed=2)
    total = 1000.0
    pred = predict([Component(a, 3.0), Component(b, 5.0)], total)
    ca, cb = 3.0 / total * 23000 / 2.0, 5.0 / total * 23000 / 4.0  # scale from measured to predicted
    e = pred["estimates"]["R"]
    assert e["sigma_s"]["value"] == pytest.approx(ca * 1e-3 + cb * 5e-4, rel=2e-3)
    assert e["sigma_s"]["std"] == pytest.approx(math.hypot(ca * 2e-5, cb * 1e-5), rel=0.06)
    # σt std includes the within-fit correlation of σa and σs (−0.5) of the first fit
    var_t_a = ca**2 * (2e-6**2 + 2e-5**2 - 2 * 0.5 * 2e-6 * 2e-5)
    var_t_b = cb**2 * (3e-6**2 + 1e-5**2)
    assert e["sigma_t"]["std"] == pytest.approx(math.sqrt(var_t_a + var_t_b), rel=0.06)
    w = [lobe["weight"] for lobe in pred["phase"]["R"]]
    assert sum(w) == pytest.approx(1.0) and w[0] == pytest.approx(ca * 1e-3 / (ca * 1e-3 + cb * 5e-4), rel=1e-6)
    assert e["g"]["value"] == pytest.approx(w[0] * 0.9 + w[1] * 0.5, abs=1e-9)


def test_predict_cli_writes_json_and_the_predicted_photo(tmp_path, capsys):
    from model.imageio import read_image

    setup = write_setup(tmp_path / "s.toml", **{"camera.resolution": [24, 24]})
    out, img = tmp_path / "p.json", tmp_path / "p.exr"
    rc = main(["predict", "--add", "Espresso:3", "--add", "regular milk:1", "--total-ml", "23000", "--out", str(out),
               "--render", str(setup), "--image", str(img)])
    assert rc == 0
    pred = json.loads(out.read_text())
    esp, milk = find_material("Espresso"), find_material("Regular Milk")
    want = 3 / 23000 * np.asarray(esp.sigma_s) + 1 / 23000 * np.asarray(milk.sigma_s)
    np.testing.assert_allclose([pred["estimates"][c]["sigma_s"]["value"] for c in "RGB"], want, rtol=1e-9)
    assert not pred["uncertain"] and "no uncertainty" in capsys.readouterr().out
    pixels, meta = read_image(img)
    assert pixels.shape == (24, 24, 3) and np.all(np.isfinite(pixels)) and pixels.max() > 0


@pytest.mark.parametrize("args, message", [
    (["--add", "Nonsense:3"], "unknown material"),
    (["--add", "Espresso"], "NAME_OR_FIT:ML"),
    (["--add", "Espresso:-1"], "positive"),
    (["--add", "Espresso:30000"], "exceeds"),
    (["--add", "Espresso:3", "--render", "x.toml"], "go together"),
    (["--add", "Espresso:3", "--out", "p.txt"], ".json"),
])
def test_predict_bad_input_exits_2(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["predict", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ BSSRDF quantities and tables


def _dipole_profile(r, sigma_a, sigma_s, g, eta):
    """Jensen et al. 2001, eq. 4: diffuse reflectance at distance r from the point of incidence."""
    s_red = sigma_s * (1 - g)
    t_red = sigma_a + s_red
    alpha = s_red / t_red
    sigma_tr = math.sqrt(3 * sigma_a * t_red)
    fdr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1 + fdr) / (1 - fdr)
    z_r = 1 / t_red
    z_v = z_r * (1 + 4 / 3 * a)
    d_r, d_v = np.sqrt(r * r + z_r * z_r), np.sqrt(r * r + z_v * z_v)
    return alpha / (4 * np.pi) * (z_r * (sigma_tr + 1 / d_r) * np.exp(-sigma_tr * d_r) / d_r**2
                                  + z_v * (sigma_tr + 1 / d_v) * np.exp(-sigma_tr * d_v) / d_v**2)


@pytest.mark.parametrize("name", ["Regular Milk", "Espresso"])
def test_bssrdf_quantities_against_hand_computation_and_the_dipole_integral(name):
    m = find_material(name)
    eta = 1.33
    q = bssrdf_quantities(m.sigma_a, m.sigma_s, m.g, eta)
    for c in range(3):
        sa, ss, g = m.sigma_a[c], m.sigma_s[c], m.g[c]
        s_red = ss * (1 - g)
        assert q["sigma_s_reduced"][c] == pytest.approx(s_red, rel=1e-12)
        assert q["sigma_t_reduced"][c] == pytest.approx(sa + s_red, rel=1e-12)
        assert q["albedo_reduced"][c] == pytest.approx(s_red / (sa + s_red), rel=1e-12)
        assert q["sigma_tr"][c] == pytest.approx(math.sqrt(3 * sa * (sa + s_red)), rel=1e-12)
        assert q["diffuse_mfp"][c] == pytest.approx(1 / math.sqrt(3 * sa * (sa + s_red)), rel=1e-12)
        # the closed-form Rd is the integral of the dipole's radial profile over the plane
        lim = 60 / q["sigma_tr"][c]
        rd, _ = integrate.quad(lambda r: 2 * np.pi * r * _dipole_profile(r, sa, ss, g, eta), 0, lim, limit=400,
                               points=[1 / q["sigma_t_reduced"][c]])
        assert q["Rd"][c] == pytest.approx(rd, rel=1e-6)
    assert fresnel_diffuse_reflectance(1.0) == pytest.approx(-1.44 + 0.71 + 0.668 + 0.0636)


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_tables_round_trip(tmp_path, fmt):
    values = np.array([[1e-5, 1e-3, 0.9], [2e-5, 1.2e-3, 0.88], [3e-5, 1.4e-3, 0.86]])
    stds = np.array([[2e-6, 1e-5, 0.002]] * 3)
    ests = [load_estimate(str(fake_fit(tmp_path / "f", values, stds))), load_estimate("Apple Juice")]
    rows = table_rows(ests, natural=True, eta=1.3)
    path = tmp_path / f"t.{fmt}"
    path.write_text(format_table(rows, fmt))
    back = read_table(path)
    assert len(back) == len(rows) == 6
    for a, b in zip(rows, back):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], float) and math.isnan(a[k]):
                assert math.isnan(b[k])
            else:
                assert b[k] == a[k], k
    # natural concentration: the fit's σs scaled by 23000/2, g unchanged; published values have std 0
    assert rows[0]["sigma_s"] == pytest.approx(1e-3 * 11500, rel=3e-3)
    assert rows[0]["g"] == pytest.approx(0.9, abs=3e-4) and rows[3]["g_std"] == 0.0
    assert rows[3]["sigma_t"] == pytest.approx(find_material("Apple Juice").sigma_t[0])


def test_table_cli_markdown_and_latex(tmp_path, capsys):
    assert main(["table", "Lowfat Milk", "Espresso", "--format", "md"]) == 0
    out = capsys.readouterr().out
    assert out.count("| Lowfat Milk |") == 3 and "σ's" in out and "Rd" in out
    assert main(["table", "Espresso", "--format", "latex", "--out", str(tmp_path / "t.tex")]) == 0
    tex = (tmp_path / "t.tex").read_text()
    assert tex.startswith(r"\begin{tabular}") and tex.count(r"\\") == 4 and r"\sigma_{tr}" in tex


# ------------------------------------------------------------------ exports


def test_pbrt_block_follows_the_pbrt_v4_syntax():
    est = load_estimate("Espresso")
    text = export_pbrt(est.at_fraction(8 / 23000), units="m")
    body = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert re.fullmatch(r'MakeNamedMedium "Espresso"', body[0])
    params = {}
    for ln in body[1:]:
        m = re.fullmatch(r'\s+"(string|rgb|float) (\w+)" \[ (.+) \]', ln)
        assert m, ln
        params[m.group(2)] = (m.group(1), m.group(3).split())
    assert params["type"] == ("string", ['"homogeneous"'])
    m = find_material("Espresso")
    np.testing.assert_allclose([float(x) for x in params["sigma_s"][1]], np.asarray(m.sigma_s) * 8 / 23000 * 1000,
                               rtol=1e-8)
    np.testing.assert_allclose([float(x) for x in params["sigma_a"][1]], np.asarray(m.sigma_a) * 8 / 23000 * 1000,
                               rtol=1e-8)
    assert -1 < float(params["g"][1][0]) < 1 and params["scale"] == ("float", ["1"])


def test_mitsuba_export_loads_renders_and_gives_the_coefficients_back(tmp_path):
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    values = np.array([[0.3, 2.0, 0.9], [0.5, 1.5, 0.85], [1.0, 1.0, 0.8]])  # 1/mm, a dense medium
    stds = np.array([[1e-3, 1e-3, 1e-3]] * 3)
    est = load_estimate(str(fake_fit(tmp_path / "f", values, stds)), seed=0)
    xml = export_mitsuba(est)
    medium = mi.load_string(xml)
    p = mi.traverse(medium)
    sigma_t = p["scale"] * np.asarray(p["sigma_t.value.value"])
    albedo = np.asarray(p["albedo.value.value"])
    pt = est.point()
    np.testing.assert_allclose(sigma_t, pt[:, 0] + pt[:, 1], rtol=1e-6)
    np.testing.assert_allclose(albedo * sigma_t, pt[:, 1], rtol=1e-6)
    assert np.all(np.asarray(p["sigma_t.value.value"]) <= 1) and np.all(albedo <= 1)
    assert p["phase_function.g"] == pytest.approx(np.sum(pt[:, 1] * pt[:, 2]) / pt[:, 1].sum(), rel=1e-6)
    # Rendered: a slab 0.4 mm thick in front of an emitter transmits exp(−σt L) (max_depth 1: no scattering)
    h = 0.2
    T = mi.ScalarTransform4f

    def scene(depth):
        return mi.load_dict({
            "type": "scene", "integrator": {"type": "volpath", "max_depth": depth},
            "sensor": {"type": "orthographic", "to_world": T().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0])
                       @ T().scale([0.01, 0.01, 1]),
                       "film": {"type": "hdrfilm", "width": 4, "height": 4, "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": 1024}},
            "back": {"type": "rectangle", "to_world": T().translate([0, 0, -1]),
                     "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1, 1, 1]}}},
            "slab": {"type": "cube", "to_world": T().scale(h), "bsdf": {"type": "null"}, "interior": medium}})

    img = np.asarray(mi.render(scene(1))).mean(axis=(0, 1))
    np.testing.assert_allclose(img, np.exp(-(pt[:, 0] + pt[:, 1]) * 2 * h), rtol=0.05)
    full = np.asarray(mi.render(scene(-1))).mean(axis=(0, 1))
    assert np.all(full > img)  # forward scattering adds light


def test_mitsuba_export_of_a_blend_uses_blendphase(tmp_path):
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    out = tmp_path / "p.json"
    assert main(["predict", "--add", "Espresso:30", "--add", "Regular Milk:10", "--total-ml", "1000",
                 "--out", str(out)]) == 0
    xml_path = tmp_path / "m.xml"
    assert main(["export", str(out), "--format", "mitsuba", "--out", str(xml_path)]) == 0
    xml = xml_path.read_text()
    assert xml.count('type="blendphase"') == 1 and xml.count('type="hg"') == 2
    p = mi.traverse(mi.load_string(xml))
    pred = json.loads(out.read_text())
    share_milk = np.mean([pred["phase"][c][1]["weight"] for c in "RGB"])
    assert p["phase_function.weight.value.value"] == pytest.approx(share_milk, rel=0.05)


@pytest.mark.parametrize("args, message", [
    (["export", "Espresso", "--format", "vray"], "invalid choice"),
    (["export", "Not A Material", "--format", "pbrt"], "unknown material"),
    (["table", "Espresso", "--eta", "-1"], "--eta"),
])
def test_export_and_table_bad_input_exit_2(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_export_of_a_four_channel_fit_is_refused(tmp_path, capsys):
    d = tmp_path / "f"
    d.mkdir()
    est = {k: {"value": 0.5, "std": 0.01, "ci90": [0.4, 0.6]} for k in ("sigma_a", "sigma_s", "sigma_t", "g")}
    (d / "fit.json").write_text(json.dumps({"units": "1/mm", "channels": list("ABCD"), "concentration": None,
                                            "estimates": {c: est for c in "ABCD"}}))
    assert main(["export", str(d), "--format", "mitsuba"]) == 2
    assert "three channels" in capsys.readouterr().err


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(units="1/m"), "units must be '1/mm'"),
    (lambda d: d["estimates"]["G"]["g"].update(value=1.5), "estimates.G.g.value 1.5 is outside"),
    (lambda d: d["estimates"]["R"]["sigma_s"].update(value=-1e-3), "estimates.R.sigma_s.value"),
    (lambda d: d["estimates"]["B"]["sigma_a"].update(std=-1e-4), "estimates.B.sigma_a"),
    (lambda d: d["estimates"]["B"]["sigma_a"].update(std=float("nan")), "estimates.B.sigma_a"),
    (lambda d: d["concentration"].update(volume_ml=0.0), "concentration: volume_ml"),
    (lambda d: d["concentration"].update(volume_ml=3e4), "concentration: volume_ml"),
    (lambda d: d.update(phase={c: [{"weight": 0.5, "g": 0.9}] for c in "RGB"}), "phase.R: HG lobes"),
    (lambda d: d.update(phase={c: [{"weight": 1.0}] for c in "RGB"}), "malformed phase"),
])
def test_a_fit_file_outside_its_physical_range_exits_2(change, message, tmp_path, capsys):
    """A fit.json or prediction that no fit could write (a medium with g = 1.5, negative
    coefficients or stds, another unit, an impossible concentration or phase) is refused
    by every command that reads one, naming the key, and nothing is written."""
    folder = fake_fit(tmp_path / "f", [[1e-5, 1e-3, 0.9]] * 3, [[1e-6, 1e-5, 0.01]] * 3)
    data = json.loads((folder / "fit.json").read_text())
    change(data)
    (folder / "fit.json").write_text(json.dumps(data))
    for argv in (["table", str(folder), "--format", "md"], ["export", str(folder), "--format", "mitsuba", "--out",
                                                                str(tmp_path / "m.xml")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, err
    assert not (tmp_path / "m.xml").exists()
