"""Trigonometry on bounded arguments by polynomials, for the quadrature's inner loops.

XLA's CPU sin/cos/atan cost 20–60 ns per element here because they reduce arbitrary
arguments; every angle in the single-scattering quadrature lies in [−π, π], where a
Taylor polynomial of degree 17 (sin) or 18 (cos) is accurate to 3e-8 and costs a few
multiply-adds. Differentiable like any polynomial.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

__all__ = ["sin_bounded", "cos_bounded"]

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
