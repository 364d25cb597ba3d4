"""argparse type factories for the `offboard` commands: every numeric flag is parsed, checked finite and in
range when the command line is read, so a bad value stops the command before anything connects or arms.

    p.add_argument("--hold", type=seconds(0, 86400, lo_open=True), ...)   # "must be a time in (0, 86400] s"
    p.add_argument("--origin-ned", type=triple("n,e,d", "m", bound=1e4), ...)

A bad value raises argparse.ArgumentTypeError; `OneLineParser` turns every usage error into one line on
stderr and exit code 2 (argparse's default prints the whole usage block first).
"""

from __future__ import annotations

import argparse
import math
from typing import cast

MAX_SHOWN = 40  # characters of a bad value quoted in the message


def shown(text) -> str:
    """repr of a bad value, cut to MAX_SHOWN characters (a one-line message whatever the value holds)."""
    r = repr(text)
    return r if len(r) <= MAX_SHOWN else r[: MAX_SHOWN - 4] + "...'"


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line, "PROG: error: WHAT; see PROG --help", exit 2.
    Subparsers made by add_subparsers() are of the same class."""

    def error(self, message: str):  # noqa: D401 - argparse API
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")

    def _get_values(self, action, arg_strings):
        # argparse drops a '--' given as the value (--hold=--) and would hand the command an empty list
        if action.nargs is None and action.option_strings and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected a value, got '--'")
        return super()._get_values(action, arg_strings)


def _num(v) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def _interval(lo, hi, lo_open, hi_open) -> str:
    a = "-inf" if lo is None else _num(lo)
    b = "inf" if hi is None else _num(hi)
    return f"{'(' if lo_open or lo is None else '['}{a}, {b}{')' if hi_open or hi is None else ']'}"


def _in_range(v: float, lo, hi, lo_open, hi_open) -> bool:
    if lo is not None and (v < lo or (lo_open and v == lo)):
        return False
    if hi is not None and (v > hi or (hi_open and v == hi)):
        return False
    return True


def _float(text) -> float | None:
    """ASCII decimal text -> float, None when it is not a number (unicode digits are refused too)."""
    t = str(text).strip()
    if not t.isascii() or len(t) > 400:
        return None
    try:
        return float(t)
    except ValueError:
        return None


def finite_float(lo=None, hi=None, unit: str = "", *, what: str = "a number", lo_open=False, hi_open=False):
    """A type: text -> float, finite and in [lo, hi] (open ends with lo_open / hi_open), else a message with
    the range and the unit. `what` names the quantity ("a time", "a height")."""
    rng = _interval(lo, hi, lo_open, hi_open) + (f" {unit}" if unit else "")

    def parse(text: str) -> float:
        v = _float(text)
        if v is None or not math.isfinite(v) or not _in_range(v, lo, hi, lo_open, hi_open):
            raise argparse.ArgumentTypeError(f"must be {what} in {rng}, got {shown(text)}")
        return v

    parse.__name__ = "number"
    # the range, kept on the parser for callers that inspect it (a plain function, hence the ignore)
    parse.lo, parse.hi, parse.lo_open, parse.hi_open, parse.unit = (  # type: ignore[attr-defined]
        lo, hi, lo_open, hi_open, unit)
    return parse


def seconds(lo=None, hi=None, **kw):
    """A time in seconds (say which clock in the flag's help: vehicle or wall seconds)."""
    return finite_float(lo, hi, "s", what="a time", **kw)


def metres(lo=None, hi=None, **kw):
    return finite_float(lo, hi, "m", what=kw.pop("what", "a distance"), **kw)


def hertz(lo=None, hi=None, **kw):
    return finite_float(lo, hi, "Hz", what="a rate", **kw)


def integer(lo=None, hi=None, unit: str = "", *, what: str = "an integer"):
    """A type: text -> int in [lo, hi] (no floats, no exponents: '1e3' is refused)."""
    rng = _interval(lo, hi, False, False) + (f" {unit}" if unit else "")

    def parse(text: str) -> int:
        t = str(text).strip()
        try:
            v = int(t, 10) if t.isascii() and len(t) <= 30 else None
        except ValueError:
            v = None
        if v is None or not _in_range(v, lo, hi, False, False):
            raise argparse.ArgumentTypeError(f"must be {what} in {rng}, got {shown(text)}")
        return v

    parse.__name__ = "integer"
    # the range, kept on the parser for callers that inspect it (a plain function, hence the ignore)
    parse.lo, parse.hi, parse.lo_open, parse.hi_open, parse.unit = (  # type: ignore[attr-defined]
        lo, hi, False, False, unit)
    return parse


def triple(names: str = "n,e,d", unit: str = "m", *, bound: float, frame: str = "NED"):
    """A type: 'a,b,c' -> (a, b, c), three finite numbers each within [-bound, bound] unit, in `frame`."""
    example = ",".join("0" for _ in names.split(","))

    def parse(text: str) -> tuple[float, float, float]:
        parts = str(text).split(",")
        v = tuple(_float(s) for s in parts) if len(parts) == 3 else ()
        if len(v) != 3 or not all(x is not None and math.isfinite(x) and abs(x) <= bound for x in v):
            raise argparse.ArgumentTypeError(
                f"must be three numbers {names} ({frame}, {unit}) each in [-{bound:g}, {bound:g}] {unit}, "
                f"got {shown(text)}; e.g. {example}")
        return cast("tuple[float, float, float]", v)  # three finite numbers: checked above

    parse.__name__ = "triple"
    # the range, kept on the parser for callers that inspect it (a plain function, hence the ignore)
    parse.lo, parse.hi, parse.lo_open, parse.hi_open, parse.unit = (  # type: ignore[attr-defined]
        -bound, bound, False, False, unit)
    return parse


