"""The tank of DESIGN.md as a Mitsuba 3 scene (scalar_rgb, volumetric path tracer).

An independent renderer of the same physics, for benchmarks only (Mitsuba is not a
dependency of dilumen): the water is a box whose front face is a dielectric interface
(water/glass, or water/air without glass) and whose other faces are black; the outer
face of the glass is a second dielectric rectangle; the bulb is a black sphere with a
uniform area emitter inside the water; the camera a pinhole with a box pixel filter.
Lengths in mm, coefficients in 1/mm. Mitsuba's HG phase function takes one g for all
channels, so each channel is rendered with its own g and the channels are assembled.
"""

from __future__ import annotations

import math
import time

import numpy as np


def _mi():
    import mitsuba as mi

    if mi.variant() != "scalar_rgb":
        mi.set_variant("scalar_rgb")
    return mi


def _rectangle(mi, center, half_x, half_y, normal_axis, sign, bsdf, interior=None):
    """An axis-aligned rectangle; its normal points along ±normal_axis."""
    T = mi.ScalarTransform4f
    c = [float(v) for v in center]
    # The unit rectangle spans [-1, 1]² in its local x, y at z = 0 with normal +z: scale its
    # local x, y (a scale of z would do nothing to a flat shape), then turn the normal.
    scale = T().scale([half_x, half_y, 1])
    if normal_axis == "z":
        rot = T().rotate([1, 0, 0], 180) if sign < 0 else T()
    elif normal_axis == "x":  # local x -> z (half_x is the extent along z), local y -> y
        rot = T().rotate([0, 1, 0], 90 * sign)
    else:  # local x -> x, local y -> z (half_y is the extent along z)
        rot = T().rotate([1, 0, 0], -90 * sign)
    shape = {"type": "rectangle", "to_world": T().translate(c) @ rot @ scale, "bsdf": bsdf}
    if interior is not None:
        shape["interior"] = interior
    return shape


def scene_dict(scene, sigma_a: float, sigma_s: float, g: float, radiance: float, spp: int, max_depth: int = -1,
               seed: int = 0, rr_depth: int = 5):
    """A Mitsuba scene dict for one channel of ``scene`` (a model.Scene)."""
    mi = _mi()
    t = scene.tank
    n_w = float(scene.medium_ior)
    cam = scene.camera
    sigma_t = sigma_a + sigma_s
    albedo = sigma_s / sigma_t if sigma_t > 0 else 0.0
    medium = {"type": "homogeneous", "sigma_t": max(sigma_t, 1e-12), "albedo": albedo, "scale": 1.0,
              "phase": {"type": "hg", "g": float(g)}}
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    ext = float(t.glass_ior) if t.wall > 0 else 1.0
    front_bsdf = {"type": "dielectric", "int_ior": n_w, "ext_ior": ext}
    if t.ar_coated:
        front_bsdf = {"type": "dielectric", "int_ior": 1.0, "ext_ior": 1.0}  # no Fresnel (TIR lost too)
    hw, hh, d = t.width / 2, t.height / 2, t.depth
    out = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": max_depth, "rr_depth": rr_depth},
        "sensor": {
            "type": "perspective",
            "fov": math.degrees(2 * math.atan(0.5 * cam.sensor_width / cam.focal_length)),
            "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(origin=[float(v) for v in cam.position],
                                                       target=[float(v) for v in cam.look_at],
                                                       up=[float(v) for v in cam.up]),
            "film": {"type": "hdrfilm", "width": cam.resolution[0], "height": cam.resolution[1],
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
        },
        "water": medium,
        "front": _rectangle(mi, [0, 0, 0], hw, hh, "z", +1, front_bsdf, {"type": "ref", "id": "water"}),
        "back": _rectangle(mi, [0, 0, -d], hw, hh, "z", -1, black, {"type": "ref", "id": "water"}),
        "left": _rectangle(mi, [-hw, 0, -d / 2], d / 2, hh, "x", -1, black, {"type": "ref", "id": "water"}),
        "right": _rectangle(mi, [hw, 0, -d / 2], d / 2, hh, "x", +1, black, {"type": "ref", "id": "water"}),
        "bottom": _rectangle(mi, [0, -hh, -d / 2], hw, d / 2, "y", -1, black, {"type": "ref", "id": "water"}),
        "top": _rectangle(mi, [0, hh, -d / 2], hw, d / 2, "y", +1, black, {"type": "ref", "id": "water"}),
        "bulb": {"type": "sphere", "center": [float(v) for v in scene.source.position],
                 "radius": float(scene.source.radius), "bsdf": black, "exterior": {"type": "ref", "id": "water"},
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [radiance] * 3}}},
    }
    if t.wall > 0 and not t.ar_coated:
        out["glass"] = _rectangle(mi, [0, 0, t.wall], hw, hh, "z", +1,
                                  {"type": "dielectric", "int_ior": float(t.glass_ior), "ext_ior": 1.0})
    return out


def check_walls(scene) -> None:
    """Raise if the Mitsuba walls do not close the tank: each face's bounding box must be
    the tank's face (an earlier version scaled the side walls' flat axis and left them 2 mm
    wide, an unbounded medium whose extra light looked like a defect of our renderer)."""
    mi = _mi()
    t = scene.tank
    hw, hh, d = t.width / 2, t.height / 2, t.depth
    want = {"front": ([-hw, -hh, 0], [hw, hh, 0]), "back": ([-hw, -hh, -d], [hw, hh, -d]),
            "left": ([-hw, -hh, -d], [-hw, hh, 0]), "right": ([hw, -hh, -d], [hw, hh, 0]),
            "bottom": ([-hw, -hh, -d], [hw, -hh, 0]), "top": ([-hw, hh, -d], [hw, hh, 0])}
    sd = scene_dict(scene, 0.0, 0.0, 0.0, 1.0, 1)
    for name, (lo, hi) in want.items():
        shape = {k: v for k, v in sd[name].items() if k != "interior"}
        box = mi.load_dict(shape).bbox()
        got = np.array([list(box.min), list(box.max)])
        if not np.allclose(got, [lo, hi], atol=1e-3 * max(hw, hh, d)):
            raise AssertionError(f"Mitsuba wall {name!r} spans {got.tolist()}, not {[lo, hi]}")


def render(scene, sigma_a, sigma_s, g, radiance=1.0, spp=64, max_depth=-1, seed=0, rr_depth=5):
    """Render every channel with its own (σa, σs, g); returns (image (H, W, C), seconds)."""
    mi = _mi()
    check_walls(scene)
    n = scene.n_channels
    sigma_a, sigma_s, g = (np.broadcast_to(np.asarray(v, float), (n,)) for v in (sigma_a, sigma_s, g))
    channels = []
    start = time.perf_counter()
    for c in range(n):
        sc = mi.load_dict(scene_dict(scene, float(sigma_a[c]), float(sigma_s[c]), float(g[c]), float(radiance), spp,
                                     max_depth, seed + c, rr_depth))
        img = np.asarray(mi.render(sc, spp=spp, seed=seed + c))
        channels.append(img[..., 0])
    return np.stack(channels, axis=-1), time.perf_counter() - start
