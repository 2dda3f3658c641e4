"""Dilution series (issue 6): joint natural coefficients, linearity, where it breaks."""

import json

import numpy as np
import pytest

from dilumen.cli import main
from fit.series import SeriesMember, fit_series
from model.estimates import MediumEstimate

NATURAL = np.array([[0.02, 4.0, 0.90], [0.03, 4.5, 0.88], [0.05, 5.0, 0.86]])  # σa, σs, g per channel


def member(c, rng, rel=0.01, g_std=0.003, bias=0.0, n=4000):
    """A fit at volume fraction c: value drawn about truth (σs pulled by ``bias``) with its
    Gaussian posterior draws."""
    truth = NATURAL * np.array([c, c, 1.0])
    std = np.abs(truth) * np.array([0.2, rel, 0.0]) + np.array([0, 0, g_std])
    value = truth * np.array([1, 1 + bias, 1]) + rng.normal(size=truth.shape) * std
    draws = value[:, None, :] + rng.normal(size=(3, n, 3)) * std[:, None, :]
    return MediumEstimate(name="milk", channels=("R", "G", "B"), draws=draws, fraction=c, values=value,
                          concentration={"volume_ml": c * 23000, "total_ml": 23000}, source=f"fit@{c}")


def test_series_recovers_natural_coefficients_with_calibrated_intervals():
    rng = np.random.default_rng(0)
    cs = [2e-5, 5e-5, 1e-4, 2e-4]
    hits, n = np.zeros((3, 2)), 200
    for _ in range(n):
        res = fit_series([SeriesMember(member(c, rng, n=600)) for c in cs])
        for k, ch in enumerate("RGB"):
            for j, key in enumerate(("sigma_s", "g")):
                lo, hi = res["natural"][ch][key]["ci90"]
                hits[k, j] += lo <= NATURAL[k, 1 if key == "sigma_s" else 2] <= hi
            assert res["linearity"][ch]["members_used"] >= 3  # a p < 0.001 false alarm is rare
    cover = hits / n
    assert np.all((cover > 0.84) & (cover < 0.96)), cover
    # four members at 1 % each: the joint σs std is 1/2 of one member's (equal weights in σs/c)
    res = fit_series([SeriesMember(member(c, rng)) for c in cs])
    assert res["natural"]["G"]["sigma_s"]["std"] == pytest.approx(0.5 * 0.01 * 4.5, rel=0.1)


def test_series_flags_where_linearity_breaks():
    rng = np.random.default_rng(1)
    cs = [2e-5, 5e-5, 1e-4, 4e-4, 1e-3]
    biases = [0.0, 0.0, 0.005, 0.15, 0.5]  # multiple scattering inflating σs at high concentration
    members = [SeriesMember(member(c, rng, bias=b)) for c, b in zip(cs, biases)]
    res = fit_series(members[::-1])  # any order in, sorted by concentration
    for k, ch in enumerate("RGB"):
        lin = res["linearity"][ch]
        assert lin["members_used"] == 3 and lin["breaks_above_fraction"] == pytest.approx(1e-4)
        assert lin["first_failing_fraction"] == pytest.approx(4e-4)
        assert lin["p_all"] < 1e-6
        est = res["natural"][ch]["sigma_s"]
        assert abs(est["value"] - NATURAL[k, 1]) < 3 * est["std"]
    assert len(res["warnings"]) == 3 and "stop scaling" in res["warnings"][0]


def test_series_breaks_on_measured_multiple_scattering():
    rng = np.random.default_rng(2)
    cs = [2e-5, 5e-5, 1e-4]
    ms = [{"R": 0.01, "G": 0.01, "B": 0.01}, {"R": 0.03, "G": 0.03, "B": 0.03}, {"R": 0.08, "G": 0.04, "B": 0.09}]
    res = fit_series([SeriesMember(member(c, rng), m) for c, m in zip(cs, ms)])
    assert res["linearity"]["R"]["members_used"] == 2 and res["linearity"]["G"]["members_used"] == 3
    assert any("multiple scattering 8.0%" in w for w in res["warnings"])


def test_series_keeps_members_corrected_for_multiple_scattering():
    """Members fitted with the correction (unbiased, ``corrected``) count despite their share
    of multiple scattering; a biased corrected member is still caught by linearity."""
    rng = np.random.default_rng(4)
    cs = [2e-5, 1e-4, 5e-4, 2e-3]
    ms = [{ch: m for ch in "RGB"} for m in (0.01, 0.06, 0.3, 1.0)]
    corrected = [{ch: True for ch in "RGB"}] * 4
    plain = fit_series([SeriesMember(member(c, rng), m) for c, m in zip(cs, ms)])
    assert all(plain["linearity"][ch]["members_used"] == 1 for ch in "RGB")
    res = fit_series([SeriesMember(member(c, rng), m, k) for c, m, k in zip(cs, ms, corrected)])
    for k, ch in enumerate("RGB"):
        assert res["linearity"][ch]["members_used"] == 4
        est = res["natural"][ch]["sigma_s"]
        assert abs(est["value"] - NATURAL[k, 1]) < 3 * est["std"]
        # four members of 1 % each: half the std of the most dilute one alone
        assert est["std"] < 0.6 * plain["natural"][ch]["sigma_s"]["std"]
    biased = [member(c, rng, bias=b) for c, b in zip(cs, (0.0, 0.0, 0.0, 0.3))]
    res = fit_series([SeriesMember(e, m, k) for e, m, k in zip(biased, ms, corrected)])
    assert all(res["linearity"][ch]["members_used"] == 3 for ch in "RGB")
    assert any("p = " in w for w in res["warnings"])


def _write_fit(folder, est: MediumEstimate, ms):
    folder.mkdir(parents=True)
    e = est.estimates()
    cov = {ch: {"params": ["sigma_a", "sigma_s", "g"], "matrix": np.cov(est.draws[c], rowvar=False).tolist()}
           for c, ch in enumerate(est.channels)}
    for c, ch in enumerate(est.channels):
        for j, k in enumerate(("sigma_a", "sigma_s", "g")):
            e[ch][k]["value"] = float(est.values[c, j])
    (folder / "fit.json").write_text(json.dumps({
        "units": "1/mm", "channels": list(est.channels), "concentration": est.concentration, "estimates": e,
        "covariance": cov, "diagnostics": {ch: {"multiple_scattering_fraction": ms} for ch in est.channels}}))
    return folder


def test_series_cli_writes_json_and_plot(tmp_path, capsys):
    rng = np.random.default_rng(3)
    fits = [str(_write_fit(tmp_path / f"f{i}", member(c, rng), 0.01 * (i + 1)))
            for i, c in enumerate([2e-5, 5e-5, 1e-4])]
    out = tmp_path / "series"
    assert main(["series", *fits, "--out", str(out)]) == 0
    res = json.loads((out / "series.json").read_text())
    assert res["linearity"]["R"]["members_used"] == 3
    assert (out / "series.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "natural sigma_s" in capsys.readouterr().out
    # one fit, or a fit without concentration: exit 2, nothing written
    assert main(["series", fits[0], "--out", str(tmp_path / "s2")]) == 2
    assert "at least two" in capsys.readouterr().err
    d = tmp_path / "noconc"
    d.mkdir()
    data = json.loads((tmp_path / "f0" / "fit.json").read_text())
    data["concentration"] = None
    (d / "fit.json").write_text(json.dumps(data))
    assert main(["series", fits[0], str(d), "--out", str(tmp_path / "s3")]) == 2
    assert "--volume-ml" in capsys.readouterr().err
    assert not (tmp_path / "s2").exists() and not (tmp_path / "s3").exists()
