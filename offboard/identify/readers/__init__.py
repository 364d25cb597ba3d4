"""Flight logs -> time series for identification, in the paper's axes (x = N, y = E, z = up), SI units.

Three formats, told apart by their first bytes (an .xz-compressed file is decompressed first), one module each:
  tlog.py       our own MAVLink telemetry log (pymavlink)
  ulog.py       PX4 ULog (pyulog)
  dataflash.py  ArduPilot DataFlash .bin (pymavlink DFReader)
and truth.py: the bundled simulator's truth CSV, which gives truth to the tlog of the same flight. flight.py:
`Flight` and `States`, what the readers return, and what they share (setpoint events -> piecewise-constant
segments, only what was flown in the air, several logs of one flight merged). This module: `read_flight`, which
tells the format and calls its reader, and the entry points the rest of identification uses.
Every reader returns a Flight; a file that is not a log, or a log without acceleration setpoints, is a
ConfigError (one line).

May import: offboard.logs (the tlog), offboard.frames, offboard.errors, pyulog, pymavlink.
Imported by: offboard.identify, offboard.commands.identify.
"""

from __future__ import annotations

import lzma
import os
import shutil
import tempfile
from pathlib import Path

from offboard.errors import ConfigError
from offboard.identify.readers.dataflash import read_dataflash
from offboard.identify.readers.flight import Flight, States, merge_same_flight
from offboard.identify.readers.tlog import read_tlog
from offboard.identify.readers.truth import TRUTH_MAGIC, attach_truth, is_truth_log, read_truth_log
from offboard.identify.readers.ulog import read_ulog

__all__ = ["Flight", "States", "attach_truth", "is_truth_log", "merge_same_flight", "read_flight",
           "read_truth_log"]


def _kind(head: bytes) -> str | None:
    if head.startswith(b"ULog\x01\x12\x35"):
        return "ulog"
    if head[:2] == b"\xa3\x95":
        return "dataflash"
    if len(head) > 8 and head[8] in (0xFD, 0xFE):
        return "tlog"
    return None


def read_flight(path) -> Flight:
    """Read one flight log (tlog, PX4 ULog, ArduPilot DataFlash .bin; optionally .xz-compressed)."""
    p = Path(path)
    name = p.name
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found; give an existing flight log") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror}); check the path") from None
    tmp = None
    try:
        if head.startswith(b"\xfd7zXZ\x00"):
            tmp = tempfile.NamedTemporaryFile(prefix="identify-", suffix=".log", delete=False)
            try:
                with lzma.open(p) as src, tmp:
                    shutil.copyfileobj(src, tmp)
            except (lzma.LZMAError, EOFError, OSError) as exc:
                raise ConfigError(f"{path}: broken .xz file ({exc}); decompress it with xz -d to check") from None
            p = Path(tmp.name)
            with open(p, "rb") as f:
                head = f.read(16)
        kind = _kind(head)
        if kind is None and head.startswith(TRUTH_MAGIC[:16]):
            raise ConfigError(f"{path}: a truth log, not a flight log; give it right after the tlog of the same "
                              "flight (offboard identify flight.tlog truth.csv)")
        if kind is None:
            raise ConfigError(f"{path}: not a flight log (expected a MAVLink tlog, a PX4 ULog or an ArduPilot "
                              "DataFlash .bin)")
        reader = {"tlog": read_tlog, "ulog": read_ulog, "dataflash": read_dataflash}[kind]
        return reader(p, name)
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp.name)
            except OSError:
                pass
