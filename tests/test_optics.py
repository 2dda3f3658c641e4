"""Camera rays, Snell's law, Fresnel, the front wall and the black walls."""

import numpy as np
import pytest

import model  # noqa: F401
from model.optics import (
    camera_basis,
    enter_water,
    exit_distance,
    fresnel_reflectance,
    front_wall_reflectance,
    front_wall_transmittance,
    intersect_sphere,
    pixel_directions,
    refract_planar,
)
from tests.conftest import make_scene


def test_camera_basis_and_pixel_orientation():
    scene = make_scene(**{"camera.resolution": [64, 48]})
    f, right, up = (np.asarray(v) for v in camera_basis(scene.camera))
    np.testing.assert_allclose(f, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(right, [1, 0, 0], atol=1e-12)  # f × up
    np.testing.assert_allclose(up, [0, 1, 0], atol=1e-12)  # right × f
    d = np.asarray(pixel_directions(scene.camera, np.array([0.5, 47.5, 24.0]), np.array([0.5, 63.5, 32.0])))
    assert d[0, 0] < 0 < d[0, 1]  # top-left pixel: left (−x) and up (+y)
    assert d[1, 0] > 0 > d[1, 1]  # bottom-right pixel: right and down
    np.testing.assert_allclose(d[2], [0, 0, -1], atol=1e-12)  # the image centre is the optical axis
    # The corner pixel centre sits at the expected sensor coordinate.
    pitch = 36.0 / 64
    expected = np.array([(0.5 - 32) * pitch, (24 - 0.5) * pitch, -135.0])
    np.testing.assert_allclose(d[0], expected / np.linalg.norm(expected), rtol=1e-12)


@pytest.mark.parametrize("n1,n2", [(1.0, 1.333), (1.0, 1.52), (1.52, 1.333), (1.333, 1.0)])
@pytest.mark.parametrize("theta_deg", [0.0, 20.0, 45.0])
def test_snell_law(n1, n2, theta_deg):
    th = np.radians(theta_deg)
    d = np.array([np.sin(th), 0.0, -np.cos(th)])
    out, cos_i, cos_t = (np.asarray(a) for a in refract_planar(d, n1, n2))
    if n1 * np.sin(th) > n2:
        assert np.isnan(cos_t)
        return
    sin_t = np.hypot(out[0], out[1])
    assert n1 * np.sin(th) == pytest.approx(n2 * sin_t, abs=1e-14)
    assert np.linalg.norm(out) == pytest.approx(1.0, abs=1e-14)
    assert out[2] < 0 and cos_i == pytest.approx(np.cos(th))


def test_fresnel_values():
    # Normal incidence: ((n1 − n2)/(n1 + n2))².
    assert float(fresnel_reflectance(1.0, 1.0, 1.5)) == pytest.approx(0.04, abs=1e-12)
    assert float(fresnel_reflectance(1.0, 1.333, 1.52)) == pytest.approx(((1.52 - 1.333) / 2.853) ** 2, rel=1e-12)
    # 45° air → n = 1.5: Rs = 0.092013, Rp = 0.008466 (Hecht, Optics, Fig. 4.49).
    assert float(fresnel_reflectance(np.cos(np.pi / 4), 1.0, 1.5)) == pytest.approx((0.092013 + 0.008466) / 2, abs=2e-6)
    # Brewster's angle: only the s polarisation reflects, Rs = sin²(θi − θt)/sin²(θi + θt).
    tb = np.arctan(1.5)
    tt = np.arcsin(np.sin(tb) / 1.5)
    rs = np.sin(tb - tt) ** 2 / np.sin(tb + tt) ** 2
    assert float(fresnel_reflectance(np.cos(tb), 1.0, 1.5)) == pytest.approx(rs / 2, rel=1e-10)
    # Grazing incidence reflects everything; beyond the critical angle too.
    assert float(fresnel_reflectance(0.0, 1.0, 1.5)) == pytest.approx(1.0)
    crit = np.arcsin(1 / 1.333)
    assert float(fresnel_reflectance(np.cos(crit + 0.01), 1.333, 1.0)) == 1.0
    assert float(fresnel_reflectance(np.cos(crit - 0.01), 1.333, 1.0)) < 1.0
    # Reversibility: R is the same from either side for corresponding angles.
    ti = 0.6
    tt = np.arcsin(np.sin(ti) / 1.52)
    assert float(fresnel_reflectance(np.cos(ti), 1.0, 1.52)) == pytest.approx(
        float(fresnel_reflectance(np.cos(tt), 1.52, 1.0)), rel=1e-12)


def test_front_wall_slab():
    scene = make_scene()
    tank = scene.tank
    cos_w = np.linspace(0.05, 1.0, 50)
    t = np.asarray(front_wall_transmittance(cos_w, tank, 1.333))
    r = np.asarray(front_wall_reflectance(cos_w, tank, 1.333))
    # Normal incidence: two faces with incoherent inter-reflections.
    r1, r2 = ((1.52 - 1.0) / 2.52) ** 2, ((1.52 - 1.333) / 2.853) ** 2
    assert t[-1] == pytest.approx((1 - r1) * (1 - r2) / (1 - r1 * r2), rel=1e-12)
    below = cos_w > np.cos(np.arcsin(1 / 1.333))
    np.testing.assert_allclose((t + r)[below], 1.0, atol=1e-12)  # energy conservation
    np.testing.assert_allclose(r[~below], 1.0, rtol=1e-12)  # total internal reflection at the glass/air face
    coated = make_scene(**{"tank.ar_coated": True}).tank
    np.testing.assert_allclose(np.asarray(front_wall_transmittance(cos_w[below], coated, 1.333)), 1.0)
    bare = make_scene(**{"tank.wall": 0.0}).tank
    assert float(front_wall_transmittance(1.0, bare, 1.333)) == pytest.approx(1 - (0.333 / 2.333) ** 2, rel=1e-12)


def test_enter_water_shift_direction_and_radiance_factor():
    scene = make_scene()
    pos = np.asarray(scene.camera.position)
    th = np.radians(4.0)
    d = np.array([np.sin(th), 0.0, -np.cos(th)])
    wr = enter_water(pos, d, scene.tank, 1.333)
    # Direction in water from air directly (parallel faces), position shifted by the glass.
    sin_w = np.sin(th) / 1.333
    np.testing.assert_allclose(np.asarray(wr.direction), [sin_w, 0, -np.sqrt(1 - sin_w**2)], atol=1e-14)
    x_outer = pos[0] + (pos[2] - 6.0) * np.tan(th)
    x_water = x_outer + 6.0 * np.tan(np.arcsin(np.sin(th) / 1.52))
    assert float(wr.origin[0]) == pytest.approx(x_water, rel=1e-12)
    assert float(wr.origin[2]) == 0.0 and bool(wr.valid)
    cos_w = np.sqrt(1 - sin_w**2)
    t = float(front_wall_transmittance(cos_w, scene.tank, 1.333))
    assert float(wr.radiance_factor) == pytest.approx(t / 1.333**2, rel=1e-12)  # the n² law
    # A ray that misses the tank is invalid and carries nothing.
    miss = enter_water(pos, np.array([0.6, 0.0, -0.8]), scene.tank, 1.333)
    assert not bool(miss.valid) and float(miss.radiance_factor) == 0.0


def test_exit_distance_and_sphere():
    scene = make_scene()
    o = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [100.0, -20.0, 0.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.6, 0.0, -0.8], [0.0, -0.6, -0.8]])
    t = np.asarray(exit_distance(o, d, scene.tank))
    np.testing.assert_allclose(t, [250.0, 150.0 / 0.6, 130.0 / 0.6])
    t0, b, t_hit, hit = (np.asarray(a) for a in intersect_sphere(o[:1], d[:1], [0, 0, -125.0], 5.0))
    assert t0[0] == 125.0 and b[0] == 0.0 and hit[0] and t_hit[0] == 120.0
    t0, b, t_hit, hit = (np.asarray(a) for a in intersect_sphere(np.array([[6.0, 0, 0]]), d[:1], [0, 0, -125.0], 5.0))
    assert b[0] == 6.0 and not hit[0] and np.isinf(t_hit[0])
