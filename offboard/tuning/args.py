"""The tuning sweep's command-line values: pole pairs, Z iterations and mrpi_outer precisions, checked (a
ConfigError names the option, what was wrong and an example).
"""

from __future__ import annotations

import math

from offboard.errors import ConfigError


def parse_pole_pairs(text: str, option: str) -> list:
    """'0.3,0.2 0.7,0.6' -> [(0.3, 0.2), (0.7, 0.6)]; each pair real, distinct, inside (-1, 1)."""
    pairs = []
    for group in str(text).replace(";", " ").split():
        parts = [p for p in group.split(",") if p != ""]
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise ConfigError(f"{option}: {group!r} is not a pole pair; write pairs like \"0.7,0.6 0.9,0.8\"") from None
        if len(vals) != 2 or not all(math.isfinite(v) for v in vals):
            raise ConfigError(f"{option}: {group!r} must be two finite numbers a,b; write pairs like \"0.7,0.6\"")
        if not all(-1.0 < v < 1.0 for v in vals):
            raise ConfigError(f"{option}: poles {group} must lie in (-1, 1) (Schur closed loop); e.g. \"0.7,0.6\"")
        if vals[0] == vals[1]:
            raise ConfigError(f"{option}: poles {group} must be distinct; e.g. \"0.7,0.6\"")
        pairs.append(vals)
    if not pairs:
        raise ConfigError(f"{option}: no pole pair given; write pairs like \"0.7,0.6 0.9,0.8\"")
    return pairs


def parse_iterations(text: str) -> list:
    """'6' | '0..8' | '2,4,6' -> sorted unique ints in [0, 50] (Z_i of the RPI sequence)."""
    s = str(text).strip()
    try:
        if ".." in s:
            a_text, b_text = s.split("..", 1)
            a, b = int(a_text), int(b_text)
            if not (0 <= a <= 50 and 0 <= b <= 50):  # before building the range (0..10**12 would not fit)
                raise ConfigError(f"--z-iterations: {text!r}: iterations must be in 0..50; write 6, 0..8 or 2,4,6")
            vals = list(range(a, b + 1))
            if not vals:
                raise ValueError
        else:
            vals = [int(v) for v in s.split(",") if v.strip() != ""]
    except ConfigError:
        raise
    except ValueError:
        raise ConfigError(f"--z-iterations: {text!r} is not an iteration list; write 6, 0..8 or 2,4,6") from None
    if not vals or any(v < 0 or v > 50 for v in vals):
        raise ConfigError(f"--z-iterations: {text!r}: iterations must be in 0..50; write 6, 0..8 or 2,4,6")
    return sorted(set(vals))


def parse_eps(text: str) -> list:
    """'0.01' | '0.05,0.01' -> floats in (0, 1] (mrpi_outer precision)."""
    try:
        vals = [float(v) for v in str(text).split(",") if v.strip() != ""]
    except ValueError:
        raise ConfigError(f"--eps: {text!r} is not a list of numbers; write 0.01 or 0.05,0.01") from None
    if not vals or any(not (0 < v <= 1) or not math.isfinite(v) for v in vals):
        raise ConfigError(f"--eps: {text!r}: each eps must be in (0, 1]; write 0.01 or 0.05,0.01")
    return vals
