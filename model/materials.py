"""The published scattering parameters of 35 materials and the presets built on them.

Source: S. G. Narasimhan, M. Gupta, C. Donner, R. Ramamoorthi, S. K. Nayar and
H. W. Jensen, "Acquiring Scattering Properties of Participating Media by Dilution",
ACM Transactions on Graphics 25(3) (Proc. SIGGRAPH 2006), Table 1, as transcribed
into the medium tables of pbrt-v2 (diluted coefficients) and of a Mitsuba-derived
table (g and the values scaled to natural concentration); ``data/narasimhan2006.csv``,
copied from ``shared/reference``. Coefficients in 1/mm for the channels R, G, B;
``volume_ml`` is the amount of material in 23 000 ml of liquid at the measured dilution.
"""

from __future__ import annotations

import csv
import difflib
import functools
import re
from dataclasses import dataclass
from importlib import resources

import numpy as np

from .errors import InputError
from .media import concentration, dilute
from .medium import Medium

__all__ = ["Material", "materials", "find_material", "PUBLISHED_TOTAL_ML", "CITATION"]

PUBLISHED_TOTAL_ML = 23000.0
CITATION = ("Narasimhan, Gupta, Donner, Ramamoorthi, Nayar and Jensen, Acquiring Scattering Properties of "
            "Participating Media by Dilution, ACM SIGGRAPH 2006, Table 1")
CHANNELS = ("R", "G", "B")


@dataclass(frozen=True)
class Material:
    """One row of Table 1: natural-concentration coefficients (1/mm) and g, per channel R, G, B."""

    name: str
    volume_ml: float  # amount used in PUBLISHED_TOTAL_ML at the published dilution
    sigma_s: tuple[float, float, float]  # natural concentration
    sigma_a: tuple[float, float, float]
    g: tuple[float, float, float]
    published_sigma_t: tuple[float, float, float]  # as published, at the dilution
    published_sigma_a: tuple[float, float, float]

    channels: tuple[str, ...] = CHANNELS

    @property
    def sigma_t(self) -> np.ndarray:
        return np.asarray(self.sigma_s) + np.asarray(self.sigma_a)

    def coefficients(self, volume_ml: float, total_ml: float = PUBLISHED_TOTAL_ML):
        """(σa, σs, g) in the tank for ``volume_ml`` of the material in ``total_ml`` of liquid."""
        c = concentration(volume_ml, total_ml)
        return dilute(self.sigma_a, c), dilute(self.sigma_s, c), np.asarray(self.g, float)

    def medium(self, volume_ml: float, total_ml: float = PUBLISHED_TOTAL_ML) -> Medium:
        sigma_a, sigma_s, g = self.coefficients(volume_ml, total_ml)
        return Medium.hg(sigma_a, sigma_s, g)

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "channels": list(self.channels),
            "published_volume_ml": self.volume_ml,
            "published_total_ml": PUBLISHED_TOTAL_ML,
            "natural": {ch: {"sigma_a": self.sigma_a[i], "sigma_s": self.sigma_s[i],
                             "sigma_t": self.sigma_a[i] + self.sigma_s[i], "g": self.g[i]}
                        for i, ch in enumerate(self.channels)},
            "published_diluted": {ch: {"sigma_t": self.published_sigma_t[i], "sigma_a": self.published_sigma_a[i]}
                                  for i, ch in enumerate(self.channels)},
            "units": "1/mm",
            "source": CITATION,
        }


def _key(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", " ", name.lower()).strip()


@functools.cache
def materials() -> tuple[Material, ...]:
    """All 35 materials, in the order of the publication."""
    text = resources.files(__package__).joinpath("data/narasimhan2006.csv").read_text(encoding="utf-8")
    out = []
    for row in csv.DictReader(text.splitlines()):
        def triple(prefix):
            return tuple(float(row[f"{prefix}_{c}"]) for c in CHANNELS)

        out.append(Material(name=row["material"], volume_ml=float(row["volume_ml"]),
                            sigma_s=triple("natural_sigma_s"), sigma_a=triple("natural_sigma_a"), g=triple("g"),
                            published_sigma_t=triple("sigma_t"), published_sigma_a=triple("sigma_a")))
    return tuple(out)


def find_material(name: str) -> Material:
    """Look a material up by name, ignoring case, spaces and punctuation."""
    wanted = _key(str(name))
    for m in materials():
        if _key(m.name) == wanted:
            return m
    close = difflib.get_close_matches(wanted, [_key(m.name) for m in materials()], n=3, cutoff=0.5)
    names = {_key(m.name): m.name for m in materials()}
    hint = f"; did you mean {', '.join(repr(names[c]) for c in close)}?" if close else " (see `dilumen materials`)"
    raise InputError(f"unknown material {name!r}{hint}")
