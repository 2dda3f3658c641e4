"""`dilumen render`: a named-channel float32 EXR equal to the library's image; bad input exits 2."""

import subprocess
import sys

import numpy as np
import pytest

from dilumen.cli import main
from model import DEFAULT_SETUP_TOML, Medium, load_setup, prepare_render, render
from model.imageio import read_image
from tests.conftest import write_setup


@pytest.fixture()
def setup_file(tmp_path):
    return write_setup(tmp_path / "setup.toml", **{"camera.resolution": [48, 40]})


def test_render_writes_named_float32_exr_and_preview(setup_file, tmp_path):
    out, preview = tmp_path / "img.exr", tmp_path / "img.png"
    rc = main(["render", "--setup", str(setup_file), "--sigma-a", "1e-5,2e-5,3e-5", "--sigma-s", "0.002",
               "--g", "0.9,0.8,0.7", "--source-radiance", "2.5", "--out", str(out), "--preview", str(preview)])
    assert rc == 0
    pixels, meta = read_image(out)
    assert meta["channels"] == ("R", "G", "B") and meta["format"] == "float" and pixels.shape == (40, 48, 3)
    scene = load_setup(setup_file)
    expected = np.asarray(render(prepare_render(scene), Medium.hg([1e-5, 2e-5, 3e-5], [0.002] * 3, [0.9, 0.8, 0.7]),
                                 2.5))
    np.testing.assert_allclose(pixels, expected, rtol=1e-6, atol=1e-12)
    png, pmeta = read_image(preview)
    assert png.shape == (40, 48, 3) and pmeta["format"] == "uint8" and png.max() > 200


def test_render_any_number_of_channels(tmp_path):
    setup = tmp_path / "mono.toml"
    setup.write_text(DEFAULT_SETUP_TOML.replace("[512, 512]", "[32, 32]").replace('["R", "G", "B"]', '["Y"]'))
    out = tmp_path / "mono.exr"
    assert main(["render", "--setup", str(setup), "--sigma-a", "0", "--sigma-s", "0.001", "--g", "0.5",
                 "--out", str(out)]) == 0
    pixels, meta = read_image(out)
    assert meta["channels"] == ("Y",) and pixels.shape == (32, 32, 1)


BAD = [
    (["--sigma-a", "-1e-3"], "--sigma-a"),
    (["--sigma-s", "-0.1"], "--sigma-s"),
    (["--g", "1.0"], "--g"),
    (["--g", "-1.2"], "--g"),
    (["--sigma-s", "0.1,0.2"], "--sigma-s"),
    (["--sigma-a", "abc"], "--sigma-a"),
    (["--source-radiance", "0"], "--source-radiance"),
    (["--g", "nan"], "--g"),
]


@pytest.mark.parametrize("change,option", BAD, ids=[b[1] + " " + b[0][1] for b in BAD])
def test_bad_values_exit_2_naming_the_option(setup_file, tmp_path, capsys, change, option):
    args = {"--sigma-a": "0", "--sigma-s": "0.001", "--g": "0.9"}
    args.update(dict(zip(change[::2], change[1::2])))
    out = tmp_path / "x.exr"
    argv = ["render", "--setup", str(setup_file), "--out", str(out)] + [a for kv in args.items() for a in kv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert option in err and len(err.splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == [setup_file]  # no partial output


def test_bad_setup_and_output_exit_2(setup_file, tmp_path, capsys):
    assert main(["render", "--setup", str(tmp_path / "nope.toml"), "--sigma-a", "0", "--sigma-s", "0",
                 "--g", "0", "--out", str(tmp_path / "a.exr")]) == 2
    assert "nope.toml" in capsys.readouterr().err
    assert main(["render", "--setup", str(setup_file), "--sigma-a", "0", "--sigma-s", "0", "--g", "0",
                 "--out", str(tmp_path / "missing" / "a.exr")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["render", "--setup", str(setup_file), "--sigma-a", "0", "--sigma-s", "0", "--g", "0",
                 "--out", str(tmp_path / "a.png")]) == 2
    assert ".exr" in capsys.readouterr().err


def test_console_script_exit_codes(setup_file, tmp_path):
    exe = [sys.executable, "-m", "dilumen"]
    ok = subprocess.run(exe + ["--version"], capture_output=True, text=True)
    assert ok.returncode == 0 and "dilumen" in ok.stdout
    bad = subprocess.run(exe + ["render", "--setup", str(setup_file), "--sigma-a", "0", "--sigma-s", "0.1",
                                "--g", "2", "--out", str(tmp_path / "o.exr")], capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    usage = subprocess.run(exe + ["render", "--setup"], capture_output=True, text=True)
    assert usage.returncode == 2 and len(usage.stderr.strip().splitlines()) == 1
