"""Flight logs: the MAVLink telemetry log (tlog) and the per-step CSV of the controller's internals.

tlog: the standard format that pymavlink (mavlogdump.py, mavutil.mavlink_connection("x.tlog")) reads:
for every MAVLink frame, an 8-byte big-endian timestamp in microseconds since the Unix epoch followed by
the raw frame as it went over the wire.

A log never raises into its caller (the link's receive and send paths, the control loop): the first write
error (disk full, EFBIG, an I/O error) is reported once through ``on_failure(message)``, the file is closed and
every later write is dropped. ``LogFailures`` decides what a failure means for the flight (it goes on, or, with
--require-log, the agent stops it safely). ``open_log`` opens a log for the CLI: a path that cannot be written,
or a previous run's log (unless overwrite), is one ConfigError line before anything is armed.
"""

from __future__ import annotations

import csv
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from offboard.errors import ConfigError

_TS = struct.Struct(">Q")


def _why(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


class _FailOnce:
    """The first write failure: reported once through on_failure(message), the file closed, later writes dropped."""

    path: Path
    _f: Any = None  # the open file (binary or text, by subclass)
    on_failure: Callable[[str], None] | None = None
    failure: str | None = None  # the failure's message once one happened
    dropped = 0                 # writes dropped after the failure
    _good: int | None = None    # bytes of complete records in the file (None: unknown)

    def _fail(self, exc: BaseException) -> None:
        if self.failure is not None:
            return
        self.failure = f"{self.path}: write failed ({_why(exc)}); nothing more is written to it"
        try:
            self._f.close()
        except (OSError, ValueError):
            pass
        if self._good is not None and self.path.is_file():
            try:  # a record cut by the full disk would spoil the file's last line/frame: keep whole ones only
                os.truncate(self.path, self._good)
            except OSError:
                pass
        if self.on_failure is not None:
            try:
                self.on_failure(self.failure)
            except Exception:  # a report must not break the caller's path either
                pass

    def _closed(self) -> bool:
        if self.failure is not None:
            self.dropped += 1
            return True
        return self._f.closed  # written after a deliberate close: nothing to report


class TlogWriter(_FailOnce):
    """Appends MAVLink frames to a tlog file, unbuffered: each frame is handed to the OS as it is written, so a
    killed run keeps every frame up to the kill (one write syscall per frame, a few microseconds).
    Never raises from write/flush/close: see the module docstring (on_failure, failure, dropped)."""

    def __init__(self, path: str | os.PathLike, append: bool = False, on_failure=None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "ab" if append else "wb", buffering=0)
        self.frames = 0
        self.on_failure = on_failure
        self._good = self._f.tell() if self.path.is_file() else None

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """One raw MAVLink frame, stamped with wall time (now unless given)."""
        if self._closed():
            return
        t = time.time() if t_unix_s is None else t_unix_s
        data = _TS.pack(int(t * 1e6)) + frame
        try:
            n = self._f.write(data)
        except (OSError, ValueError, OverflowError) as exc:
            self._fail(exc)
            return
        if n is not None and n < len(data):  # a short write: the disk filled up inside this frame
            self._fail(OSError(28, f"short write, {n} of {len(data)} bytes: disk full or file size limit"))
            return
        self.frames += 1
        if self._good is not None:
            self._good += len(data)

    def flush(self) -> None:
        if self.failure is None and not self._f.closed:
            try:
                self._f.flush()
            except (OSError, ValueError) as exc:
                self._fail(exc)

    def close(self) -> None:
        if self.failure is None and not self._f.closed:
            try:
                self._f.flush()
                self._f.close()
            except (OSError, ValueError) as exc:
                self._fail(exc)


STEP_FIELDS = (
    ["time_boot_ms", "phase", "status", "in_tube", "tube_distance", "solve_time_ms"]
    + [f"x{i}" for i in range(6)]
    + [f"x_bar{i}" for i in range(6)]
    + [f"u{i}" for i in range(3)]
    + [f"u_bar{i}" for i in range(3)]
    + [f"K_dx{i}" for i in range(3)]
    + [f"ref{i}" for i in range(3)]
    + [f"accel_ned{i}" for i in range(3)]
    + [f"w{i}" for i in range(6)]  # the step's one-step residual x̂ - (A x̂ + B u) of the previous step, paper axes
)
"""steps.csv columns. x, x_bar: paper state (p_x, v_x, p_y, v_y, p_z, v_z) relative to the current
reference; u, u_bar, K_dx = K (x - x_bar) = u - u_bar: paper axes (z up); ref: the current reference
(x, y, z) about the scenario origin; accel_ned: the acceleration actually sent, NED."""


class StepLog(_FailOnce):
    """One CSV row per controller step, flushed as written (a crash loses nothing).
    Never raises from write/close: see the module docstring (on_failure, failure, dropped)."""

    def __init__(self, path: str | os.PathLike, on_failure=None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", newline="")
        self._w = csv.writer(self._f)
        self.rows = 0
        self.on_failure = on_failure
        self._good = 0 if self.path.is_file() else None
        try:
            self._w.writerow(STEP_FIELDS)
            self._f.flush()
            self._mark()
        except OSError as exc:
            self._fail(exc)

    def _mark(self) -> None:
        if self._good is not None:
            self._good = self._f.buffer.tell()

    def write(self, time_boot_ms, phase, status, in_tube, tube_distance, solve_time_s,
              x, x_bar, u, u_bar, reference, accel_ned, residual=None) -> None:
        if self._closed():
            return
        row = [int(time_boot_ms), phase, status, int(bool(in_tube)), f"{float(tube_distance):.6g}",
               f"{solve_time_s * 1e3:.4f}"]
        row += [f"{float(v):.6g}" for v in x]
        row += [f"{float(v):.6g}" for v in x_bar]
        row += [f"{float(v):.6g}" for v in u]
        row += [f"{float(v):.6g}" for v in u_bar]
        row += [f"{float(a) - float(b):.6g}" for a, b in zip(u, u_bar, strict=True)]
        row += [f"{float(v):.6g}" for v in reference]
        row += [f"{float(v):.6g}" for v in accel_ned]
        row += ["nan"] * 6 if residual is None else [f"{float(v):.6g}" for v in residual]  # nan: no residual
        try:
            self._w.writerow(row)
            self._f.flush()
            self._mark()
        except (OSError, ValueError) as exc:
            self._fail(exc)
            return
        self.rows += 1

    def close(self) -> None:
        if self.failure is None and not self._f.closed:
            try:
                self._f.close()
            except (OSError, ValueError) as exc:
                self._fail(exc)


class LogFailures:
    """What a log's write failure means for the flight. Give it as every log's ``on_failure``.

    Without ``require``: ``log(message + "; the flight goes on without it")``, once per log. With ``require``
    (--require-log): the flight is stopped safely through the agent's own abort (MPC stopped, zero acceleration,
    then Hold/Brake; outcome "log_failed"). A failure before ``attach(agent)`` stops the flight at attach."""

    def __init__(self, log=None, require: bool = False):
        self.log = log
        self.require = require
        self.failures: list[str] = []
        self.agent: Any = None

    def __call__(self, message: str) -> None:
        self.failures.append(message)
        if self.require:
            if self.agent is not None:
                self._stop(message)
        elif self.log is not None:
            self.log(f"{message}; the flight goes on without it")

    def attach(self, agent) -> None:
        self.agent = agent
        if self.require and self.failures:
            self._stop(self.failures[0])

    def _stop(self, message: str) -> None:
        self.agent.abort("log_failed", f"{message}; --require-log: stopping the MPC, zero acceleration, then "
                                       + ("BRAKE" if self.agent.link.vehicle.autopilot == "ardupilot" else "HOLD"))


def _has_data(path: Path, kind) -> bool:
    """A previous run's log: a tlog with any frame, a steps.csv with more than its header."""
    try:
        if path.stat().st_size == 0:
            return False
        if kind is StepLog:
            with open(path, "rb") as f:
                return len(f.read(1 << 16).splitlines()) > 1
    except OSError:
        return False
    return True


def open_log(kind, path: str | os.PathLike, flag: str, *, overwrite: bool = False, on_failure=None):
    """A TlogWriter or StepLog for the CLI, or one ConfigError line naming ``flag`` (exit 2, nothing armed):
    a directory, a missing parent directory, a path that cannot be written, or (unless ``overwrite``) a
    regular file that already holds a previous run's log."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{flag}: {p} is a directory; give a file path (e.g. {flag} {p / 'flight.tlog'})"
                          if kind is TlogWriter else f"{flag}: {p} is a directory; give a file path "
                          f"(e.g. {flag} {p / 'steps.csv'})")
    if not p.parent.is_dir():
        raise ConfigError(f"{flag}: directory {p.parent} does not exist; create it or give another path")
    if not overwrite and p.is_file() and _has_data(p, kind):
        raise ConfigError(f"{flag}: {p} already holds a previous run's log; give another path, or --overwrite "
                          "to replace it")
    try:
        log = kind(p, on_failure=None)
    except OSError as exc:
        raise ConfigError(f"{flag}: cannot write {p} ({_why(exc)}); give a writable path") from None
    if log.failure is not None:  # its first write (steps.csv's header) failed: before anything is armed
        log.close()
        why = log.failure.split("write failed (", 1)[-1].split(")", 1)[0]
        raise ConfigError(f"{flag}: cannot write {p} (its first write failed: {why}); give a writable path")
    log.on_failure = on_failure
    return log


def read_steps(path: str | os.PathLike) -> dict:
    """steps.csv -> dict of numpy arrays: time_boot_ms (n,), x, x_bar (n, 6), u, u_bar, K_dx, ref,
    accel_ned (n, 3), solve_time_ms, tube_distance (n,), in_tube (n,) bool, status and phase (lists), and w
    (n, 6): the one-step residual of each step (NaN where there was none, written as nan; also in a log without
    the columns)."""
    import numpy as np

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))

    def cols(prefix, n):
        return np.array([[float(r[f"{prefix}{i}"]) for i in range(n)] for r in rows]).reshape(len(rows), n)

    return {
        "time_boot_ms": np.array([int(r["time_boot_ms"]) for r in rows], dtype=np.int64),
        "phase": [r["phase"] for r in rows],
        "status": [r["status"] for r in rows],
        "in_tube": np.array([r["in_tube"] == "1" for r in rows], dtype=bool),
        "tube_distance": np.array([float(r["tube_distance"]) for r in rows]),
        "solve_time_ms": np.array([float(r["solve_time_ms"]) for r in rows]),
        "x": cols("x", 6), "x_bar": cols("x_bar", 6), "u": cols("u", 3), "u_bar": cols("u_bar", 3),
        "K_dx": cols("K_dx", 3), "ref": cols("ref", 3), "accel_ned": cols("accel_ned", 3),
        "w": np.array([[float(r.get(f"w{i}") or "nan") for i in range(6)] for r in rows]).reshape(len(rows), 6),
    }


def read_tlog(path: str | os.PathLike, types: list[str] | None = None):
    """Iterate the messages of a tlog with pymavlink (the same reader mavlogdump uses)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path))
    try:
        while True:
            m = mlog.recv_match(type=types)
            if m is None:
                return
            yield m
    finally:
        mlog.close()


RUN_FILES = ("flight.tlog", "steps.csv", "summary.json")
"""The files of one demo run in its output directory."""


def add_log_arguments(p, demo: bool = False) -> None:
    """--require-log and --overwrite for `offboard fly` (demo=False) and `offboard demo`."""
    p.add_argument("--require-log", action="store_true",
                   help="a log write failure (disk full, I/O error) stops the flight safely: MPC stopped, zero "
                        "acceleration, then Hold/Brake (default: said once, the flight goes on without the log)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into --out even if it holds a previous run (default: refuse an explicit --out; "
                        "the default ./demo-out moves on to ./demo-out-2, -3, ...)" if demo else
                        "replace an existing --tlog/--steps file that holds a previous run (default: refuse)")


def demo_out_dir(out: str | os.PathLike | None, default: str, *, overwrite: bool = False) -> Path:
    """`offboard demo`'s output directory, created and checked writable before anything starts.

    A previous run's files (flight.tlog, steps.csv, summary.json) are never overwritten silently: an explicit
    --out DIR holding them is refused (one ConfigError line) unless ``overwrite``; the default DIR, ``default``,
    moves on to the first free ``default-2``, ``default-3``, ... (the summary names the directory used)."""
    def previous(d: Path) -> list[str]:
        return [n for n in RUN_FILES if (d / n).exists()] if d.is_dir() else []

    if out is not None:
        d = Path(out)
        found = previous(d)
        if found and not overwrite:
            raise ConfigError(f"--out: {d} holds a previous run ({', '.join(found)}); give another --out, or "
                              "--overwrite to replace its files")
    else:
        d = Path(default)
        n = 1
        while previous(d) and not overwrite:
            n += 1
            d = Path(f"{default}-{n}")
    if d.exists() and not d.is_dir():
        raise ConfigError(f"--out: {d} is a file, not a directory; give a directory path")
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"--out: cannot write in {d} ({_why(exc)}); give a writable directory") from None
    return d
