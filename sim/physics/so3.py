"""Rotation-matrix arithmetic for the compiled loop: 3x3 matrices as row-major 9-tuples of floats (FRD -> NED for
an attitude R), so that the same scalar code runs compiled by numba or as plain Python."""

from __future__ import annotations

import math

from ._kernel_jit import jit


@jit
def mat_mul(a00, a01, a02, a10, a11, a12, a20, a21, a22,
            b00, b01, b02, b10, b11, b12, b20, b21, b22):
    """A B (row-major 9-tuples in, row-major 9-tuple out)."""
    return (a00 * b00 + a01 * b10 + a02 * b20,
            a00 * b01 + a01 * b11 + a02 * b21,
            a00 * b02 + a01 * b12 + a02 * b22,
            a10 * b00 + a11 * b10 + a12 * b20,
            a10 * b01 + a11 * b11 + a12 * b21,
            a10 * b02 + a11 * b12 + a12 * b22,
            a20 * b00 + a21 * b10 + a22 * b20,
            a20 * b01 + a21 * b11 + a22 * b21,
            a20 * b02 + a21 * b12 + a22 * b22)


@jit
def exp_map(ox, oy, oz):
    """exp(Omega^) = I + a K + b K^2 (Rodrigues; K = Omega^, K^2 = Omega Omega^T - th2 I) of a rotation vector
    Omega (rad), row-major; the series of a and b near th = 0."""
    th2 = ox * ox + oy * oy + oz * oz
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    dg = 1.0 - b * th2
    return (dg + b * ox * ox, b * ox * oy - a * oz, b * ox * oz + a * oy,
            b * ox * oy + a * oz, dg + b * oy * oy, b * oy * oz - a * ox,
            b * ox * oz - a * oy, b * oy * oz + a * ox, dg + b * oz * oz)
