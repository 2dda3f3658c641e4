"""The material database of Narasimhan et al. (2006) and the dilution rule."""

import json

import numpy as np
import pytest

from dilumen.cli import main
from model import InputError
from model.materials import PUBLISHED_TOTAL_ML, find_material, materials
from model.media import concentration, dilute


def test_all_35_materials_are_there_and_consistent():
    rows = materials()
    assert len(rows) == 35 and len({m.name for m in rows}) == 35
    for m in rows:
        c = m.volume_ml / PUBLISHED_TOTAL_ML
        # σs from the diluted table (σt − σa) matches the natural σs times c (two transcriptions).
        diluted_s = np.array(m.published_sigma_t) - np.array(m.published_sigma_a)
        natural = np.array(m.sigma_s)
        ok = natural * c > 2e-5  # beyond the table's rounding
        np.testing.assert_allclose(diluted_s[ok], natural[ok] * c, rtol=0.03)
        assert np.all(np.abs(m.g) < 1) and np.all(np.array(m.sigma_a) >= 0)


def test_lookup_ignores_case_and_punctuation():
    assert find_material("lowfat milk").name == "Lowfat Milk"
    assert find_material("HEAD & SHOULDERS shampoo").name == "Head & Shoulders Shampoo"
    assert find_material("pacific-ocean surface water").name == "Pacific Ocean Surface Water"
    with pytest.raises(InputError, match="unknown material 'milk shake'"):
        find_material("milk shake")


def test_dilution_rule():
    m = find_material("Espresso")
    sigma_a, sigma_s, g = m.coefficients(8.0, 23000.0)
    np.testing.assert_allclose(sigma_a + sigma_s, m.published_sigma_t, rtol=0.01)  # back to the paper's values
    np.testing.assert_allclose(g, m.g)
    a2, s2, _ = m.coefficients(16.0, 23000.0)
    np.testing.assert_allclose(s2, 2 * sigma_s)  # linear in concentration
    assert concentration(5, 1000) == 0.005
    np.testing.assert_allclose(dilute([1.0, 2.0], 0.5), [0.5, 1.0])
    for bad in ((0, 10), (-1, 10), (20, 10), (1, 0), (float("nan"), 1)):
        with pytest.raises(InputError):
            concentration(*bad)


def test_materials_command(capsys):
    assert main(["materials"]) == 0
    out = capsys.readouterr().out
    assert "35 materials" in out and "Lowfat Milk" in out and "Narasimhan" in out
    assert main(["materials", "regular milk", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["name"] == "Regular Milk" and data["natural"]["G"]["g"] == 0.714
    assert main(["materials", "no such thing"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown material" in err and len(err.splitlines()) == 1
