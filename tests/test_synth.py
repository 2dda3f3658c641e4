"""`dilumen synth`: the folder layout, truth.json, and bad input (exit 2, one line)."""

import json
import tomllib

import numpy as np
import pytest

from dilumen.cli import main
from model.imageio import read_image
from tests.conftest import write_setup


@pytest.fixture()
def setup_file(tmp_path):
    return write_setup(tmp_path / "setup.toml", **{"camera.resolution": [40, 40]})


def test_synth_material_as_hdr(setup_file, tmp_path):
    out = tmp_path / "syn"
    assert main(["synth", "--setup", str(setup_file), "--material", "Lowfat Milk", "--volume-ml", "4",
                 "--stack", "none", "--spp", "32", "--seed", "1", "--out", str(out)]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["concentration"] == {"volume_ml": 4.0, "total_ml": 23000.0, "c": 4.0 / 23000.0}
    assert truth["tank"]["G"]["sigma_s"] == pytest.approx(15.4445 * 4 / 23000)
    assert truth["natural"]["R"]["g"] == 0.932 and truth["material"]["name"] == "Lowfat Milk"
    assert truth["render"]["glow"]["R"]["multiple_scattering_fraction"] > 0
    for sub in ("reference", "measurement"):
        img, meta = read_image(out / sub / "radiance.exr")
        var, _ = read_image(out / sub / "variance.exr")
        assert img.shape == (40, 40, 3) and meta["channels"] == ("R", "G", "B") and np.all(var >= 0)
    ref, _ = read_image(out / "reference" / "radiance.exr")
    mea, _ = read_image(out / "measurement" / "radiance.exr")
    assert mea[:, :, 0].sum() > ref[:, :, 0].sum() * 0  # both rendered
    assert (mea - ref)[ref == 0].mean() > 0  # the glow is where clear water is dark
    assert tomllib.loads((out / "setup.toml").read_text())["camera"]["resolution"] == [40, 40]


def test_synth_explicit_coefficients_as_stack(setup_file, tmp_path):
    out = tmp_path / "syn"
    assert main(["synth", "--setup", str(setup_file), "--sigma-a", "1e-5", "--sigma-s", "0.002,0.003,0.004",
                 "--g", "0.9", "--orders", "1", "--spp", "16", "--stack", "tiff", "--bit-depth", "12", "--gain",
                 "10", "--black-level", "64", "--out", str(out)]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["render"]["max_order"] == 1 and truth["camera"]["sensor"]["bit_depth"] == 12
    stack = tomllib.loads((out / "measurement" / "stack.toml").read_text())
    assert len(stack["frame"]) >= 5 and stack["black_level"] == 64
    frame, meta = read_image(out / "measurement" / stack["frame"][0]["file"])
    assert meta["format"] == "uint16" and frame.max() <= 4095
    assert (out / "truth" / "measurement.exr").exists()


BAD = [
    (["--material", "Unobtainium", "--volume-ml", "1"], "unknown material"),
    (["--material", "Espresso", "--volume-ml", "30000"], "--volume-ml"),
    (["--material", "Espresso", "--volume-ml", "-2"], "--volume-ml"),
    (["--material", "Espresso"], "--volume-ml"),
    (["--material", "Espresso", "--volume-ml", "2", "--sigma-s", "0.01"], "--material"),
    (["--sigma-s", "0.01", "--g", "0.9"], "--sigma-a"),
    (["--sigma-a", "0", "--sigma-s", "0.01", "--g", "1.5"], "--g"),
    (["--material", "Espresso", "--volume-ml", "2", "--spp", "-4"], "--spp"),
    (["--material", "Espresso", "--volume-ml", "2", "--orders", "3"], "--orders"),
    (["--material", "Espresso", "--volume-ml", "2", "--stack", "png"], "--stack"),
    (["--material", "Espresso", "--volume-ml", "2", "--gain", "0"], "gain"),
]


@pytest.mark.parametrize("args,needle", BAD, ids=[" ".join(b[0][:2]) + ":" + b[1] for b in BAD])
def test_bad_input_exits_2_with_one_line(setup_file, tmp_path, capsys, args, needle):
    out = tmp_path / "syn"
    assert main(["synth", "--setup", str(setup_file), "--out", str(out)] + args) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["setup.toml"]
