"""argparse types for `python -m sim`: numeric flags are finite and in range when the command line is read
(the message names the range and the unit), and usage errors are one line on stderr with exit code 2."""

from __future__ import annotations

import argparse
import math


class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line, "PROG: error: WHAT; see PROG --help", exit 2 (no usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())}; see {self.prog} --help\n")

    def _get_values(self, action, arg_strings):  # argparse drops a '--' value (--seed=--): refuse it
        if action.nargs is None and action.option_strings and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected a value, got '--'")
        return super()._get_values(action, arg_strings)


def shown(text) -> str:
    r = repr(text)
    return r if len(r) <= 40 else r[:36] + "...'"


def number(lo: float, hi: float, unit: str, *, lo_open: bool = False, integer: bool = False):
    """A type: ASCII text -> a finite float (int with integer=True) in [lo, hi] (or (lo, hi] with lo_open)."""
    a, b = (str(lo), str(hi)) if integer else (f"{lo:g}", f"{hi:g}")
    rng = f"{'(' if lo_open else '['}{a}, {b}] {unit}".rstrip()

    def parse(text: str):
        t = str(text).strip()
        try:
            v = (int(t, 10) if integer else float(t)) if t.isascii() and len(t) <= (30 if integer else 400) else None
        except ValueError:
            v = None
        if v is None or not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"must be {'an integer' if integer else 'a number'} in {rng}, "
                                             f"got {shown(text)}")
        return v

    parse.__name__ = "number"
    parse.lo, parse.hi = lo, hi  # type: ignore[attr-defined]  # mypy does not model attributes set on a function
    return parse
