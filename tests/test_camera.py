"""The camera simulator: digital numbers with the sensor model's mean and variance,
clipping at the full well, EXIF exposure times through OpenImageIO, stack files."""

import tomllib

import numpy as np
import pytest

from data_synthetic.camera import SensorModel, expose, glare_halo, plan_exposures, simulate_stack, write_stack
from model.imageio import read_image, srgb_decode

SENSORS = [SensorModel(), SensorModel(gain=2.5, full_well=9000, read_noise=6.0, black_level=64, bit_depth=12),
           SensorModel(gain=0.6, full_well=9000, read_noise=2.0, black_level=512, bit_depth=14)]


@pytest.mark.parametrize("sensor", SENSORS, ids=["16bit", "12bit", "14bit"])
@pytest.mark.parametrize("electrons", [20.0, 800.0, 5000.0])
def test_digital_numbers_have_the_model_mean_and_variance(sensor, electrons):
    radiance = np.full((400, 500, 1), electrons / (sensor.sensitivity * 0.01))
    dn = expose(radiance, 0.01, sensor, np.random.default_rng(1)).astype(float)
    mean = sensor.black_level + electrons / sensor.gain
    var = electrons / sensor.gain**2 + sensor.read_noise**2 / sensor.gain**2 + 1 / 12
    n = dn.size
    assert abs(dn.mean() - mean) < 5 * np.sqrt(var / n)
    # The sample variance of N normal-ish values has a relative sd of √(2/N).
    assert dn.var() == pytest.approx(var, rel=6 * np.sqrt(2 / n) + 0.01)


@pytest.mark.parametrize("sensor", SENSORS, ids=["16bit", "12bit", "14bit"])
def test_clipping_at_the_full_well(sensor):
    rng = np.random.default_rng(2)
    full = sensor.full_well
    radiance = np.array([0.95, 1.2, 5.0, 1e6]) * full / (sensor.sensitivity * 1.0)
    dn = expose(np.repeat(radiance[None, :, None], 2000, axis=0), 1.0, sensor, rng).astype(float)
    sat = sensor.saturation_dn
    assert sat == min(sensor.black_level + full / sensor.gain, sensor.white_level)
    assert np.all(dn[:, 1:] == sat) and np.all(dn <= sat)
    assert np.mean(dn[:, 0] == sat) < 0.01  # 95 % of the full well is not yet saturated


def test_exif_exposure_times_round_trip(tmp_path):
    sensor = SensorModel()
    yy, xx = np.mgrid[0:16, 0:20]
    radiance = 1e-3 * np.stack([xx / 20, yy / 16, (xx + yy) / 36], axis=-1)  # smooth, as JPEG expects
    exposures = [1 / 8000, 1 / 250, 0.0333, 1.0, 30.0]
    stack = simulate_stack(radiance, exposures, sensor, seed=4)
    for fmt, ext in (("tiff", "tif"), ("jpeg", "jpg")):
        folder = tmp_path / fmt
        write_stack(folder, stack, ("R", "G", "B"), fmt)
        for k, t in enumerate(exposures):
            pixels, meta = read_image(folder / f"exp_{k:03d}.{ext}")
            assert float(meta["ExposureTime"]) == pytest.approx(t, rel=1e-6)
            if fmt == "tiff":
                assert meta["format"] == "uint16"
                np.testing.assert_array_equal(pixels, stack.frames[k])
            else:
                assert meta["format"] == "uint8"
                linear = (stack.frames[k] - sensor.black_level) / (sensor.saturation_dn - sensor.black_level)
                # JPEG is lossy: the decoded sRGB values follow the linear signal to a few codes.
                decoded = srgb_decode(pixels / 255.0)
                assert np.median(np.abs(decoded - np.clip(linear, 0, 1))) < 0.01
        listed = tomllib.loads((folder / "stack.toml").read_text())
        assert [f["exposure"] for f in listed["frame"]] == pytest.approx(exposures)
        assert listed["response"] == ("linear" if fmt == "tiff" else "srgb")


def test_plan_covers_the_dynamic_range():
    sensor = SensorModel()
    radiance = np.full((50, 50, 1), 1e-7)
    radiance[25, 25] = 0.5
    times = plan_exposures(radiance, sensor, stops=2.0)
    assert sensor.sensitivity * 0.5 * times[0] <= 0.61 * sensor.full_well
    assert sensor.sensitivity * 1e-7 * times[-1] >= 0.2 * sensor.full_well
    assert np.allclose(np.diff(np.log2(times)), 2.0)


def test_optional_effects():
    img = np.zeros((64, 64, 1))
    img[32, 32] = 1.0
    halo = glare_halo(img, 0.1, 3.0)
    assert halo.sum() == pytest.approx(img.sum(), rel=0.02)  # a PSF spreads, it does not create light
    assert halo[32, 32, 0] == pytest.approx(0.9, abs=0.01) and halo[32, 40, 0] > 0
    flat = np.full((60, 80, 1), 1e-4)
    vig = simulate_stack(flat, [0.01], SensorModel(vignetting=1.0), seed=0, focal_px=60.0).frames[0][..., 0]
    assert (vig[30, 40] - 256.0) > (vig[2, 2] - 256.0) * 1.5  # cos⁴: 0.35 at the corner
    jit = simulate_stack(np.random.default_rng(0).uniform(0, 1e-4, (40, 40, 1)), [0.01, 0.02, 0.04],
                         SensorModel(jitter=0.5), seed=3)
    assert any(abs(dy) > 0.05 for dy, _ in jit.shifts)
    assert SensorModel().to_dict()["white_level"] == 65535
    with pytest.raises(ValueError):
        SensorModel(gain=0)
