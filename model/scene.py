"""The lit aquarium: tank, water, spherical bulb, pinhole camera and colour channels.

Geometry follows DESIGN.md. Tank frame (right-handed, millimetres): origin at the
centre of the inner surface of the front wall, x right and y up as the camera sees
them, z out of the tank toward the camera. Water fills −depth ≤ z ≤ 0, |x| ≤ width/2,
|y| ≤ height/2; the front wall is a glass slab 0 ≤ z ≤ wall (wall = 0: a bare air–water
interface); every other wall is black. The source is an isotropic emitting sphere
wholly inside the water. The camera is a pinhole in air, in front of the front wall.

Scene objects are immutable equinox Modules, i.e. PyTrees: their numbers are leaves
that JAX can trace, their discrete settings (resolution, channel names, AR coating)
are static.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import equinox as eqx
import numpy as np

from .errors import SetupError

__all__ = [
    "Tank",
    "Source",
    "Camera",
    "Scene",
    "parse_setup",
    "load_setup",
    "DEFAULT_SETUP_TOML",
    "default_scene",
    "with_resolution",
    "scene_to_toml",
    "image_symmetries",
]


class Tank(eqx.Module):
    """Inner size of the tank and its front wall (lengths in mm)."""

    width: float
    height: float
    depth: float
    wall: float
    glass_ior: float
    ar_coated: bool = eqx.field(static=True, default=False)


class Source(eqx.Module):
    """Isotropic emitting sphere in the water: centre (mm, tank frame) and radius (mm)."""

    position: np.ndarray
    radius: float


class Camera(eqx.Module):
    """Pinhole camera in air. ``resolution`` is (width, height) in pixels."""

    resolution: tuple[int, int] = eqx.field(static=True)
    focal_length: float
    sensor_width: float
    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray

    @property
    def width(self) -> int:
        return self.resolution[0]

    @property
    def height(self) -> int:
        return self.resolution[1]

    @property
    def pixel_pitch(self) -> float:
        """Side of a (square) pixel on the sensor, mm."""
        return float(self.sensor_width) / self.resolution[0]


class Scene(eqx.Module):
    """Everything geometric about one measurement setup."""

    tank: Tank
    medium_ior: float
    source: Source
    camera: Camera
    channels: tuple[str, ...] = eqx.field(static=True, default=("R", "G", "B"))

    @property
    def n_channels(self) -> int:
        return len(self.channels)


DEFAULT_SETUP_TOML = """\
[tank]
width = 300.0           # inner size along x, mm
height = 300.0          # inner size along y, mm
depth = 250.0           # inner size along z (away from the camera), mm
wall = 6.0              # front wall thickness, mm (0 = no glass slab)
glass_ior = 1.52
ar_coated = false       # true: the front wall transmits without Fresnel loss

[medium]
ior = 1.333             # refractive index of the water

[source]                # an isotropic emitting sphere inside the water
position = [0.0, 0.0, -125.0]
radius = 5.0

[camera]                # pinhole, outside the tank, looking through the front wall
resolution = [512, 512] # width, height in pixels
focal_length = 135.0    # mm
sensor_width = 36.0     # mm; pixels are square
position = [0.0, 0.0, 1500.0]
look_at = [0.0, 0.0, -125.0]
up = [0.0, 1.0, 0.0]

[channels]
names = ["R", "G", "B"]
"""

# key -> kind, required
_SCHEMA: dict[str, dict[str, tuple[str, bool]]] = {
    "tank": {
        "width": ("positive", True),
        "height": ("positive", True),
        "depth": ("positive", True),
        "wall": ("nonnegative", True),
        "glass_ior": ("ior", True),
        "ar_coated": ("bool", False),
    },
    "medium": {"ior": ("ior", True)},
    "source": {"position": ("vec3", True), "radius": ("positive", True)},
    "camera": {
        "resolution": ("resolution", True),
        "focal_length": ("positive", True),
        "sensor_width": ("positive", True),
        "position": ("vec3", True),
        "look_at": ("vec3", True),
        "up": ("vec3", True),
    },
    "channels": {"names": ("names", True)},
}
_REQUIRED_SECTIONS = ("tank", "medium", "source", "camera")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_value(where: str, key: str, kind: str, v: Any) -> Any:
    name = f"[{where}] {key}"
    if kind in ("positive", "nonnegative", "ior"):
        if not _is_number(v):
            raise SetupError(f"{name} must be a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise SetupError(f"{name} must be finite, got {v!r}")
        if kind == "positive" and v <= 0:
            raise SetupError(f"{name} must be positive, got {v!r}")
        if kind == "nonnegative" and v < 0:
            raise SetupError(f"{name} must not be negative, got {v!r}")
        if kind == "ior" and v < 1.0:
            raise SetupError(f"{name} is an index of refraction and must be at least 1, got {v!r}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            raise SetupError(f"{name} must be true or false, got {v!r}")
        return v
    if kind == "vec3":
        if not (isinstance(v, list) and len(v) == 3 and all(_is_number(x) for x in v)):
            raise SetupError(f"{name} must be a list of 3 numbers, got {v!r}")
        arr = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise SetupError(f"{name} must be finite, got {v!r}")
        return arr
    if kind == "resolution":
        if not (
            isinstance(v, list)
            and len(v) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        ):
            raise SetupError(f"{name} must be a list of 2 integers [width, height], got {v!r}")
        if min(v) <= 0:
            raise SetupError(f"{name} must be positive, got {v!r}")
        return (int(v[0]), int(v[1]))
    if kind == "names":
        if not (isinstance(v, list) and v and all(isinstance(x, str) and x for x in v)):
            raise SetupError(f"{name} must be a non-empty list of channel names, got {v!r}")
        if len(set(v)) != len(v):
            raise SetupError(f"{name} has duplicate channel names: {v!r}")
        return tuple(v)
    raise AssertionError(kind)


def _norm(v: np.ndarray) -> float:
    return float(np.sqrt(np.dot(v, v)))


def _check_geometry(tank: Tank, source: Source, camera: Camera) -> None:
    c, r = source.position, source.radius
    half_w, half_h = tank.width / 2, tank.height / 2
    inside = (
        abs(c[0]) + r <= half_w
        and abs(c[1]) + r <= half_h
        and c[2] + r <= 0.0
        and c[2] - r >= -tank.depth
    )
    if not inside:
        raise SetupError(
            f"[source] position/radius: the sphere at {c.tolist()} with radius {r} mm is not "
            f"wholly inside the water (|x| ≤ {half_w}, |y| ≤ {half_h}, −{tank.depth} ≤ z ≤ 0)"
        )
    p = camera.position
    if abs(p[0]) <= half_w and abs(p[1]) <= half_h and -tank.depth <= p[2] <= tank.wall:
        raise SetupError(
            f"[camera] position {p.tolist()} is inside the tank (the front wall's outer face is at z = {tank.wall})"
        )
    if p[2] <= tank.wall:
        raise SetupError(
            f"[camera] position {p.tolist()} is not in front of the front wall "
            f"(it must have z > {tank.wall}, the wall's outer face)"
        )
    f = camera.look_at - p
    if _norm(f) == 0:
        raise SetupError("[camera] look_at equals position: the camera has no viewing direction")
    f = f / _norm(f)
    if _norm(camera.up) == 0 or _norm(np.cross(f, camera.up)) < 1e-9 * _norm(camera.up):
        raise SetupError(f"[camera] up {camera.up.tolist()} is parallel to the viewing direction")
    if f[2] >= 0:
        raise SetupError(
            "[camera] look_at: the camera does not look through the front wall (it looks away from the tank)"
        )
    s = (tank.wall - p[2]) / f[2]
    hit = p + s * f
    if abs(hit[0]) > half_w or abs(hit[1]) > half_h:
        raise SetupError(
            f"[camera] look_at: the viewing direction meets the front wall's plane at "
            f"({hit[0]:.1f}, {hit[1]:.1f}) mm, outside the wall (|x| ≤ {half_w}, |y| ≤ {half_h})"
        )


def parse_setup(data: dict[str, Any], source_name: str = "setup") -> Scene:
    """Validate a parsed setup TOML (a dict) and build the :class:`Scene`.

    Raises
    ------
    SetupError
        One line, prefixed by ``source_name``, naming the key and what is wrong.
    """
    try:
        return _parse_setup(data)
    except SetupError as e:
        raise SetupError(f"{source_name}: {e}") from None


def _parse_setup(data: dict[str, Any]) -> Scene:
    if not isinstance(data, dict):
        raise SetupError("the setup must be a TOML table")
    for section in data:
        if section not in _SCHEMA:
            raise SetupError(f"unknown section [{section}]")
    for section in _REQUIRED_SECTIONS:
        if section not in data:
            raise SetupError(f"missing section [{section}]")
    values: dict[str, dict[str, Any]] = {}
    for section, schema in _SCHEMA.items():
        table = data.get(section)
        if table is None:
            values[section] = {}
            continue
        if not isinstance(table, dict):
            raise SetupError(f"[{section}] must be a table, got {table!r}")
        for key in table:
            if key not in schema:
                raise SetupError(f"unknown key [{section}] {key}")
        out = {}
        for key, (kind, required) in schema.items():
            if key not in table:
                if required:
                    raise SetupError(f"missing key [{section}] {key}")
                continue
            out[key] = _check_value(section, key, kind, table[key])
        values[section] = out

    tv = values["tank"]
    tank = Tank(
        width=tv["width"],
        height=tv["height"],
        depth=tv["depth"],
        wall=tv["wall"],
        glass_ior=tv["glass_ior"],
        ar_coated=tv.get("ar_coated", False),
    )
    source = Source(position=values["source"]["position"], radius=values["source"]["radius"])
    cv = values["camera"]
    camera = Camera(
        resolution=cv["resolution"],
        focal_length=cv["focal_length"],
        sensor_width=cv["sensor_width"],
        position=cv["position"],
        look_at=cv["look_at"],
        up=cv["up"],
    )
    _check_geometry(tank, source, camera)
    channels = values["channels"].get("names", ("R", "G", "B"))
    return Scene(
        tank=tank, medium_ior=values["medium"]["ior"], source=source, camera=camera, channels=channels
    )


def load_setup(path: str | Path) -> Scene:
    """Read and validate a setup file (TOML, DESIGN.md) into a :class:`Scene`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SetupError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SetupError(f"{path}: cannot read the setup file ({e})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SetupError(f"{path}: not valid TOML ({e})") from None
    return parse_setup(data, str(path))


def with_resolution(scene: Scene, resolution: tuple[int, int]) -> Scene:
    """The same setup with the camera's (width, height) in pixels changed (same sensor)."""
    import dataclasses

    return dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, resolution=tuple(resolution)))


def image_symmetries(scene: Scene, tol: float = 1e-9) -> list[np.ndarray]:
    """The pixel maps of the setup's mirror symmetries, identity first.

    The tank is a box centred on the z axis, so the mirrors x → −x, y → −y and, for a
    square tank, the swap x ↔ y (and their products: the dihedral group of the square)
    map its walls onto themselves. Such a mirror M is a symmetry of the whole scene when
    it also fixes the bulb's centre, the camera's position and viewing direction, and maps
    the camera's right and up vectors onto ± each other (onto the sensor's own axes) —
    then every radiance in the image obeys I(M x) = I(x), and a Monte Carlo estimate may
    be averaged over the group's images: unbiased, with the variance of |group| times the
    paths where the estimates are independent (the default setup: a group of 8).

    Returns
    -------
    list of (H·W,) int arrays: map[p] is the flat (row-major) pixel that symmetry sends
    pixel p to (the identity first); [identity] when the setup has no symmetry.
    """
    from .optics import camera_basis  # optics imports this module

    nx, ny = scene.camera.resolution
    identity = np.arange(nx * ny)
    pos = np.asarray(scene.camera.position, float)
    f, right, up = (np.asarray(v, float) for v in camera_basis(scene.camera))
    centre = np.asarray(scene.source.position, float)
    scale = max(float(np.max(np.abs(pos))), float(scene.tank.width), 1.0)
    mirrors = [np.diag([sx, sy, 1.0]) for sx in (1.0, -1.0) for sy in (1.0, -1.0)]
    if abs(scene.tank.width - scene.tank.height) <= tol * scale:
        swap = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        mirrors += [m @ swap for m in mirrors]
    rows, cols = np.divmod(identity, nx)
    # sensor coordinates of the pixel centres, in pixels, from the image's centre
    xs, ys = cols + 0.5 - 0.5 * nx, 0.5 * ny - (rows + 0.5)
    maps = [identity]
    for m in mirrors[1:]:
        fixed = (np.allclose(m @ centre, centre, atol=tol * scale) and np.allclose(m @ pos, pos, atol=tol * scale)
                 and np.allclose(m @ f, f, atol=tol))
        if not fixed:
            continue
        # M's action on the sensor plane in the (right, up) basis: a signed permutation
        a = np.array([[right @ (m @ right), right @ (m @ up)], [up @ (m @ right), up @ (m @ up)]])
        if not np.allclose(np.abs(a), np.round(np.abs(a)), atol=1e-9) or abs(abs(np.linalg.det(a)) - 1) > 1e-9:
            continue
        a = np.round(a)
        if a[0, 1] != 0 and nx != ny:  # a swap needs a square image
            continue
        x2, y2 = a[0, 0] * xs + a[0, 1] * ys, a[1, 0] * xs + a[1, 1] * ys
        col2 = np.round(x2 + 0.5 * nx - 0.5).astype(int)
        row2 = np.round(0.5 * ny - y2 - 0.5).astype(int)
        maps.append(row2 * nx + col2)
    return maps


def default_scene(resolution: tuple[int, int] | None = None) -> Scene:
    """The setup of DESIGN.md, optionally at another resolution."""
    data = tomllib.loads(DEFAULT_SETUP_TOML)
    if resolution is not None:
        data["camera"]["resolution"] = list(resolution)
    return parse_setup(data, "default setup")


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (tuple, list, np.ndarray)):
        return "[" + ", ".join(_fmt(x) for x in np.asarray(v).tolist()) + "]"
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, int):
        return str(v)
    return repr(float(v))


def scene_to_toml(scene: Scene) -> str:
    """Write a :class:`Scene` back as a setup file (round-trips through :func:`parse_setup`)."""
    t, s, c = scene.tank, scene.source, scene.camera
    lines = [
        "[tank]",
        f"width = {_fmt(t.width)}",
        f"height = {_fmt(t.height)}",
        f"depth = {_fmt(t.depth)}",
        f"wall = {_fmt(t.wall)}",
        f"glass_ior = {_fmt(t.glass_ior)}",
        f"ar_coated = {_fmt(t.ar_coated)}",
        "",
        "[medium]",
        f"ior = {_fmt(scene.medium_ior)}",
        "",
        "[source]",
        f"position = {_fmt(s.position)}",
        f"radius = {_fmt(s.radius)}",
        "",
        "[camera]",
        f"resolution = [{c.resolution[0]}, {c.resolution[1]}]",
        f"focal_length = {_fmt(c.focal_length)}",
        f"sensor_width = {_fmt(c.sensor_width)}",
        f"position = {_fmt(c.position)}",
        f"look_at = {_fmt(c.look_at)}",
        f"up = {_fmt(c.up)}",
        "",
        "[channels]",
        "names = [" + ", ".join(_fmt(n) for n in scene.channels) + "]",
        "",
    ]
    return "\n".join(lines)
