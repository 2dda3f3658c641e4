"""Trigonometry on bounded arguments by polynomials, for the quadrature's inner loops.

XLA's CPU sin/cos/atan cost 20–60 ns per element here because they reduce arbitrary
arguments; every angle in the single-scattering quadrature lies in [−π, π], where a
Taylor polynomial of degree 17 (sin) or 18 (cos) is accurate to 3e-8 and costs a few
multiply-adds. Differentiable like any polynomial.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

__all__ = ["sin_bounded", "cos_bounded", "atan_fast"]

_SIN = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(9))  # x, x^3, ..., x^17
_COS = tuple((-1) ** k / math.factorial(2 * k) for k in range(10))  # 1, x^2, ..., x^18


def _horner(coeffs, x2):
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = acc * x2 + c
    return acc


def sin_bounded(x):
    """sin(x) for |x| ≤ π (absolute error < 3e-8)."""
    x = jnp.asarray(x)
    return x * _horner(_SIN, x * x)


def cos_bounded(x):
    """cos(x) for |x| ≤ π (absolute error < 4e-9)."""
    x = jnp.asarray(x)
    return _horner(_COS, x * x)


def atan_fast(x):
    """arctan(x) for any real x, by range reduction and the Cephes ``atanf`` polynomial.

    Absolute error below 2e-7 rad in float32 (Moshier, Cephes Math Library, atanf.c).
    """
    x = jnp.asarray(x)
    a = jnp.abs(x)
    big = a > 2.414213562373095  # tan(3π/8)
    mid = (a > 0.4142135623730950) & ~big  # tan(π/8)
    y = jnp.where(big, -1.0 / jnp.where(big, a, 1.0), jnp.where(mid, (a - 1.0) / (a + 1.0), a))
    base = jnp.where(big, 0.5 * math.pi, jnp.where(mid, 0.25 * math.pi, 0.0))
    z = y * y
    poly = (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z * y + y
    return jnp.sign(x) * (base + poly)
