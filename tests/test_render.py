"""The single-scattering image: quadrature against brute force, limits, symmetry,
Beer–Lambert, gradients, sub-pixel bulb flux, float32 against float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

from data_synthetic.brute_force import single_scatter_ray
from model import Medium, prepare_render, render, render_components
from model.render import RenderSettings, prepare_points, trace_points
from tests.conftest import make_scene, rays_at_impact

NO_MIRROR = RenderSettings(wall_reflection=False)


def _glow_at(scene, rows, cols, medium, settings=NO_MIRROR, dtype=jnp.float64):
    geom = prepare_points(scene, rows, cols, settings, dtype=dtype)
    glow, bulb = render_components(geom, medium, 1.0)
    return np.asarray(glow)[0], np.asarray(bulb)[0]


@pytest.fixture(scope="module")
def default_scene_512():
    return make_scene()


# Rays by impact parameter b/r: on-axis, inside and outside grazing, near, table, far.
CASES = {"on-axis": 0.0, "grazing-inside": 0.99, "grazing-outside": 1.01, "near": 1.5, "table": 3.0, "far": 10.0}


@pytest.mark.parametrize("g", [0.0, 0.5, 0.9, 0.95])
def test_quadrature_matches_brute_force(default_scene_512, g):
    scene = default_scene_512
    r = scene.source.radius
    rows, cols = rays_at_impact(scene, [f * r for f in CASES.values()])
    tr = trace_points(scene, rows, cols)
    sigma_a, sigma_s = 2e-5, 0.004
    glow, _ = _glow_at(scene, rows, cols, Medium.hg([sigma_a], [sigma_s], [g]))
    for k, name in enumerate(CASES):
        ref = tr["factor"][k] * single_scatter_ray(
            tr["origin"][k], tr["direction"][k], tr["t_end"][k], scene.source.position, r,
            sigma_s, sigma_a + sigma_s, [(1.0, g)], n_per_panel=8, epsrel=1e-6)
        assert glow[k, 0] == pytest.approx(ref, rel=2e-3), f"{name}: b = {tr['b'][k]:.3f} mm"


def test_quadrature_oblique_camera_and_mixture(oblique_scene):
    """An oblique view of an off-centre bulb with a two-lobe mixture (forward + backward)."""
    scene = oblique_scene
    r = scene.source.radius
    rows, cols = rays_at_impact(scene, [1.2 * r, 2.5 * r, 8 * r], row=38.0)
    tr = trace_points(scene, rows, cols)
    medium = Medium(jnp.array([1e-4]), jnp.array([0.006]), jnp.array([[0.8, 0.2]]), jnp.array([[0.92, -0.3]]))
    glow, _ = _glow_at(scene, rows, cols, medium)
    for k in range(len(rows)):
        ref = tr["factor"][k] * single_scatter_ray(
            tr["origin"][k], tr["direction"][k], tr["t_end"][k], scene.source.position, r,
            0.006, 0.0061, [(0.8, 0.92), (0.2, -0.3)], n_per_panel=8, epsrel=1e-6)
        assert glow[k, 0] == pytest.approx(ref, rel=2e-3), f"b = {tr['b'][k]:.3f} mm"


def test_isotropic_glow_closed_form_in_the_limit_of_no_extinction(default_scene_512):
    """g = 0, σt → 0: the glow is σs L/(4π) ∫ Ω(t) dt with Ω = 2π(1 − √(1 − r²/d²))."""
    scene = default_scene_512
    r = scene.source.radius
    depth = -float(scene.source.position[2])
    sigma_s = 1e-9
    rows, cols = rays_at_impact(scene, [0.0, 4.0 * r])
    tr = trace_points(scene, rows, cols)
    glow, _ = _glow_at(scene, rows, cols, Medium.hg([0.0], [sigma_s], [0.0]))
    glow = glow[:, 0] / sigma_s

    def antiderivative(d):
        return d - np.sqrt(d * d - r * r) + r * np.arccos(r / d)

    # Through the centre at normal incidence: d runs from the front wall (depth) down to r.
    assert tr["b"][0] < 1e-9 and tr["t_hit"][0] == pytest.approx(depth - r)
    exact = 0.5 * (antiderivative(depth) - antiderivative(r)) * tr["factor"][0]
    assert glow[0] == pytest.approx(exact, rel=1e-5)
    b, t0, t_end = tr["b"][1], tr["t0"][1], tr["t_end"][1]
    solid = lambda t: 2 * np.pi * (1 - np.sqrt(1 - r * r / (b * b + (t - t0) ** 2)))  # noqa: E731
    exact = quad(solid, 0, t_end, points=[t0], epsrel=1e-12, limit=200)[0] / (4 * np.pi) * tr["factor"][1]
    assert glow[1] == pytest.approx(exact, rel=1e-5)


def test_point_source_form_is_low_near_the_bulb(default_scene_512):
    """For g = 0.93 the point form π r² L p(cos ψ)/d² underestimates the glow near the bulb."""
    scene = default_scene_512
    r = scene.source.radius
    g, sigma_s = 0.93, 1e-4
    rows, cols = rays_at_impact(scene, [4 * r, 10 * r, 30 * r])
    tr = trace_points(scene, rows, cols)
    glow, _ = _glow_at(scene, rows, cols, Medium.hg([0.0], [sigma_s], [g]))
    deficit = []
    for k in range(3):
        b, t0 = tr["b"][k], tr["t0"][k]

        def point_form(t):
            d = np.hypot(b, t - t0)
            mu = (t0 - t) / d
            p = (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * mu) ** 1.5)
            return sigma_s * np.exp(-sigma_s * (t + d - r)) * np.pi * r * r * p / d**2

        pf = quad(point_form, 0, tr["t_end"][k], points=[t0], epsrel=1e-11, limit=300)[0] * tr["factor"][k]
        deficit.append(1 - pf / glow[k, 0])
    assert 0.03 < deficit[0] < 0.07  # measured 5.3 % at 4 bulb radii
    assert 0.005 < deficit[1] < 0.02  # 0.95 % at 10
    assert 0 < deficit[2] < 0.002  # and it vanishes far away


def _outer_face_image(x, scene):
    """Path from the bulb's centre via the glass's outer face to x, found independently:
    brentq on the lateral distance, and the image's solid angle from a finite-difference
    Jacobian of where perturbed directions land. Returns (solid angle, water path,
    direction of travel of the light arriving at x, cos θ in the water)."""
    from scipy.optimize import brentq

    c = np.asarray(scene.source.position)
    n_w, n_g, wall = scene.medium_ior, scene.tank.glass_ior, scene.tank.wall

    def trace(direction):
        """From x along direction (upward), through the glass, reflected at z = wall, back down."""
        d = direction / np.linalg.norm(direction)
        p1 = x + (-x[2] / d[2]) * d
        sin_w = np.hypot(d[0], d[1])
        sin_g = n_w / n_g * sin_w
        horiz = d[:2] / max(sin_w, 1e-300)
        p3 = p1.copy()
        p3[:2] += 2 * wall * sin_g / np.sqrt(1 - sin_g**2) * horiz
        down = np.array([d[0], d[1], -d[2]])
        return p3, down

    horiz = c[:2] - x[:2]
    rho = np.linalg.norm(horiz)
    z_sum = -x[2] - c[2]
    h_dir = horiz / rho if rho > 1e-9 else np.array([1.0, 0.0])

    def miss(theta):
        d = np.array([*(np.sin(theta) * h_dir), np.cos(theta)])
        p3, down = trace(d)
        t = (c[2] - p3[2]) / down[2]
        return np.linalg.norm((p3 + t * down)[:2] - x[:2]) - rho

    theta = brentq(miss, 0.0, np.arctan(rho / z_sum), xtol=1e-14) if rho > 1e-9 else 0.0
    d0 = np.array([*(np.sin(theta) * h_dir), np.cos(theta)])
    e1 = np.cross(d0, [0.0, 1.0, 0.0] if rho <= 1e-9 else [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d0, e1)

    def land(direction):  # where the path crosses the plane through c normal to its final direction
        p, w = trace(direction)
        t = (c - p) @ w
        return p + t * w

    h = 1e-7
    j1 = (land(d0 + h * e1) - land(d0 - h * e1)) / (2 * h)
    j2 = (land(d0 + h * e2) - land(d0 - h * e2)) / (2 * h)
    area = np.linalg.norm(np.cross(j1, j2))
    path = z_sum / np.cos(theta)
    # The light runs the path backwards: it reaches x travelling along −d0.
    return np.pi * scene.source.radius**2 / area, path, -d0, np.cos(theta)


def test_wall_reflection_term(default_scene_512):
    """The glow of the bulb's Fresnel images in the front wall's two faces, against an
    independent 1-D integral (plane mirror for the inner face; root-finding and a
    numerical Jacobian for the outer face, whose path crosses the glass twice)."""
    from model.optics import _wall_faces

    scene = default_scene_512
    r = scene.source.radius
    c = np.asarray(scene.source.position)
    rows, cols = rays_at_impact(scene, [0.0, 20.0, 120.0])
    tr = trace_points(scene, rows, cols)
    sigma_s = 0.002
    for g in (0.0, 0.9):
        medium = Medium.hg([0.0], [sigma_s], [g])
        with_m, _ = _glow_at(scene, rows, cols, medium, RenderSettings())
        without, _ = _glow_at(scene, rows, cols, medium, NO_MIRROR)
        mirror = with_m[:, 0] - without[:, 0]
        c_img = np.array([c[0], c[1], -c[2]])

        def hg(mu):
            return (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * mu) ** 1.5)

        for k in range(len(rows)):
            o, u = tr["origin"][k], tr["direction"][k]

            def inner(t):
                v = o + t * u - c_img
                d = np.linalg.norm(v)
                r_inner = float(_wall_faces(-v[2] / d, scene.tank, scene.medium_ior)[1])
                solid = 2 * np.pi * (1 - np.sqrt(1 - (r / d) ** 2))
                return sigma_s * np.exp(-sigma_s * (t + d - r)) * solid * hg(-(v / d) @ u) * r_inner

            def outer(t):
                solid, path, arrival, cos_w = _outer_face_image(o + t * u, scene)
                r_out, r_in = (float(a) for a in _wall_faces(cos_w, scene.tank, scene.medium_ior))
                refl = (1 - r_in) ** 2 * r_out / (1 - r_out * r_in)
                return sigma_s * np.exp(-sigma_s * (t + path - r)) * solid * hg(-arrival @ u) * refl

            exact = (quad(inner, 0, tr["t_end"][k], epsrel=1e-9, limit=200)[0]
                     + quad(outer, 0, tr["t_end"][k], epsrel=1e-7, limit=100)[0]) * tr["factor"][k]
            assert mirror[k] == pytest.approx(exact, rel=2e-3), f"g = {g}, ray {k}"
            # Small in the middle of the tank: light must scatter backwards to reach the camera.
            assert 0 < mirror[k] / without[k, 0] < (0.05 if g == 0 else 0.01)


def test_image_is_symmetric_for_a_centred_setup(small_scene):
    img = np.asarray(render(prepare_render(small_scene), Medium.hg([1e-5], [0.003], [0.9])))[..., 0]
    scale = img.max()
    np.testing.assert_allclose(img, img[:, ::-1], atol=1e-6 * scale)
    np.testing.assert_allclose(img, img[::-1, :], atol=1e-6 * scale)
    np.testing.assert_allclose(img, img.T, atol=1e-6 * scale)


def test_no_glow_without_scattering(small_scene):
    glow, bulb = render_components(prepare_render(small_scene), Medium.hg([0.01], [0.0], [0.9]))
    assert float(jnp.max(jnp.abs(glow))) == 0.0 and float(jnp.max(bulb)) > 0.0


def test_beer_lambert_for_the_bulb(small_scene):
    depth = -float(small_scene.source.position[2])
    r = small_scene.source.radius
    axis = prepare_points(small_scene, [48.0], [48.0])  # the ray through the bulb's centre
    geom = prepare_render(small_scene, dtype=jnp.float64)
    clear = Medium.hg([0.0], [0.0], [0.0])
    _, axis_clear = render_components(axis, clear)
    _, image_clear = render_components(geom, clear)
    for sigma_t in (0.001, 0.01, 0.03):
        medium = Medium.hg([sigma_t / 2], [sigma_t / 2], [0.5])
        _, bulb = render_components(axis, medium)
        # The axis meets the bulb's nearest point, depth − r behind the wall.
        assert float(bulb[0, 0, 0] / axis_clear[0, 0, 0]) == pytest.approx(np.exp(-sigma_t * (depth - r)), rel=1e-9)
        _, bulb = render_components(geom, medium)
        flux = float(jnp.sum(bulb) / jnp.sum(image_clear))
        assert np.exp(-sigma_t * depth) < flux < np.exp(-sigma_t * (depth - r))


def test_bulb_flux_without_refraction_matches_the_projected_disk():
    """Water and glass of index 1: the bulb's image is a disk of radius f·tan(asin(r/D))."""
    for res in (64, 96, 160):  # bulb radius ≈ 1.2, 1.8, 3.0 pixels
        scene = make_scene(**{"camera.resolution": [res, res], "medium.ior": 1.0, "tank.wall": 0.0})
        geom = prepare_render(scene, dtype=jnp.float64)
        _, bulb = render_components(geom, Medium.hg([0.0], [0.0], [0.0]))
        pitch = 36.0 / res
        distance = 1500.0 + 125.0
        alpha = np.arcsin(5.0 / distance)
        disk = np.pi * (135.0 * np.tan(alpha)) ** 2
        assert float(jnp.sum(bulb)) * pitch**2 == pytest.approx(disk, rel=0.01), f"{res} px"


def test_bulb_flux_with_refraction_matches_dense_supersampling():
    """Through glass and water, against the hit fraction of 64 × 64 rays per pixel."""
    scene = make_scene(**{"camera.resolution": [80, 80]})
    geom = prepare_render(scene, dtype=jnp.float64)
    _, bulb = render_components(geom, Medium.hg([0.0], [0.0], [0.0]))
    rows, cols = np.nonzero(np.asarray(bulb)[..., 0] > 0)
    i0, i1, j0, j1 = rows.min() - 1, rows.max() + 2, cols.min() - 1, cols.max() + 2
    n = 64
    off = (np.arange(n) + 0.5) / n
    rr, cc = np.meshgrid(np.arange(i0, i1)[:, None] + off[None, :], np.arange(j0, j1)[:, None] + off[None, :],
                         indexing="ij")
    tr = trace_points(scene, rr.ravel(), cc.ravel())
    dense = np.sum(tr["hit"] * tr["factor"]) / n**2
    assert float(jnp.sum(bulb)) == pytest.approx(dense, rel=0.01)
    assert int(np.sum(np.asarray(bulb)[..., 0] > 0)) < 40  # it really spans only a few pixels


def test_float32_is_accurate(small_scene):
    medium = Medium.hg([1e-5, 3e-5], [0.001, 0.004], [0.93, 0.5])
    glow_a, bulb_a = (np.asarray(x) for x in render_components(prepare_render(small_scene), medium))
    glow_b, bulb_b = (np.asarray(x) for x in render_components(prepare_render(small_scene, dtype=jnp.float64), medium))
    assert glow_a.dtype == np.float32 and glow_b.dtype == np.float64
    np.testing.assert_allclose(bulb_a, bulb_b, rtol=1e-6, atol=0)
    # The glow: relative 1e-4 wherever it is within 1e4 of its brightest; beyond, in dim
    # corner pixels of very short rays, table values cancel in float32 and only the
    # absolute error (below 1e-6 of the peak) is small.
    peak = glow_b.max(axis=(0, 1))
    bright = glow_b > 1e-4 * peak
    assert np.max(np.abs(glow_a[bright] / glow_b[bright] - 1)) < 1e-4
    assert np.max((np.abs(glow_a - glow_b) / peak)[~bright]) < 1e-6


@pytest.fixture(scope="module")
def tiny_geometry():
    scene = make_scene(**{"camera.resolution": [24, 24], "camera.focal_length": 60.0})
    return prepare_render(scene, dtype=jnp.float64)


def _image_of(geom, params):
    sigma_a, sigma_s, g, radiance = params[0:3], params[3:6], params[6:9], params[9]
    return render(geom, Medium.hg(sigma_a, sigma_s, g), radiance)


# Compiled once per test process, shared by the parametrised cases. Forward mode, as the
# fit and the sampler differentiate the renderer (reverse mode through the model is
# checked against finite differences in tests/test_fit.py; its program here cost 42 s).
_jacobian = jax.jit(jax.jacfwd(_image_of, argnums=1))
_image = jax.jit(_image_of)


def test_gradients_match_finite_differences(tiny_geometry):
    params = jnp.array([2e-5, 4e-5, 1e-4, 0.002, 0.003, 0.004, 0.93, 0.6, -0.2, 1.7])
    rng = np.random.default_rng(0)
    jac = _jacobian(tiny_geometry, params)
    assert jac.shape == (24, 24, 3, 10) and bool(jnp.all(jnp.isfinite(jac)))
    for k in range(10):
        step = 1e-4 * abs(float(params[k]))
        e = jnp.zeros(10).at[k].set(step)
        fd = (_image(tiny_geometry, params + e) - _image(tiny_geometry, params - e)) / (2 * step)
        w = rng.normal(size=fd.shape)
        assert float(jnp.sum(w * jac[..., k])) == pytest.approx(float(jnp.sum(w * fd)), rel=1e-5, abs=1e-14)


@pytest.mark.parametrize("g", [-0.9, 0.0, 0.5, 0.95, 0.995])
@pytest.mark.parametrize("sigma_a,sigma_s", [(0.0, 1e-7), (1e-3, 0.05)])
def test_gradients_are_finite_across_the_valid_range(tiny_geometry, g, sigma_a, sigma_s):
    params = jnp.array([sigma_a] * 3 + [sigma_s] * 3 + [g] * 3 + [1.0])
    jac = _jacobian(tiny_geometry, params)
    assert bool(jnp.all(jnp.isfinite(jac)))


def test_pixels_are_box_means_of_the_glow():
    """A sensor pixel averages its area: the model's pixels (48 × 48) against the mean of
    8 × 8 sub-pixels (the same setup rendered at 384 × 384), in rings about the bulb and in
    the band of pixels next to the tank's walls, where the rays' path to the black walls
    bends. Measured: rings within 0.048 %, the band's mean +0.007 % (0.12 % in |err|).
    Without the centre rays' curvature term, with 3 × 3 sub-rays wherever the path bends
    and sub-rays of 0.05 of the distance from the bulb (the settings until stop 37): rings
    up to 0.31 % off, the band +0.11 % (0.22 % in |err|); before those (3 × 3 rays where the
    footprint exceeded 0.15 of the distance, nothing for the band) rings up to 1.9 % off,
    the band +0.96 % (1.4 % in |err|)."""
    from scipy.ndimage import distance_transform_edt

    from fit.problem import inside_tank

    n, k = 48, 8
    medium = Medium.hg([2e-4], [4e-3], [0.9])

    def glow(scene):
        return np.asarray(render_components(prepare_render(scene), medium, 1.0)[0], float)[..., 0]

    scene = make_scene(**{"camera.resolution": [n, n]})
    mean = glow(make_scene(**{"camera.resolution": [n * k, n * k]})).reshape(n, k, n, k).mean(axis=(1, 3))
    pix = glow(scene)
    inside = inside_tank(scene).reshape(n, n)
    rows, cols = np.mgrid[0:n, 0:n] + 0.5
    w = mean * inside
    d = np.hypot(rows - np.sum(rows * w) / w.sum(), cols - np.sum(cols * w) / w.sum())
    for lo in range(20):
        ring = inside & (d >= lo) & (d < lo + 1)
        assert pix[ring].sum() / mean[ring].sum() == pytest.approx(1.0, abs=1e-3), lo
    band = inside & (distance_transform_edt(inside) <= 3)
    err = np.where(band, pix / np.maximum(mean, 1e-300) - 1.0, 0.0)
    assert abs(np.sum(err * mean) / np.sum(mean * band)) < 5e-4
    assert np.sum(np.abs(err) * mean) / np.sum(mean * band) < 2.5e-3
