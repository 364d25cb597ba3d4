"""`offboard fly --setpoint-copies N`: each new acceleration setpoint goes out N times back to back (on a lossy link
a setpoint is then lost only when every copy is), the re-sends between periods as before; the flight is the same.
Against the real simulator process in lockstep; what was sent is read back from the flight's tlog."""

from __future__ import annotations

import json
import os
from itertools import groupby

import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.cli import main  # noqa: E402
from offboard.logs import read_tlog  # noqa: E402
from offboard.processes.simulator import SimProcess  # noqa: E402

ACCEL_ONLY = 0x0C3F


def _fly(tmp_path, capsys, copies: int):
    tlog = tmp_path / f"c{copies}.tlog"
    with SimProcess(autopilot="px4", seed=3, startup="instant") as sim:
        code = main(["fly", "--connect", sim.url, "--hold", "2", "--json", "--quiet", "--setpoint-copies",
                     str(copies), "--tlog", str(tlog), "--steps", str(tmp_path / f"c{copies}.csv")])
    s = json.loads(capsys.readouterr().out)
    assert code == 0 and s["outcome"] == "completed", s["outcome_line"]
    ours = [m for m in read_tlog(tlog, ["SET_POSITION_TARGET_LOCAL_NED"])
            if m.get_srcSystem() == 255 and m.type_mask == ACCEL_ONLY]
    # runs of the same setpoint in send order: (its stamp, how many frames in a row)
    runs = [(k[0], len(list(g))) for k, g in groupby(ours, key=lambda m: (m.time_boot_ms, m.afx, m.afy, m.afz))]
    return s, runs


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_each_new_acceleration_setpoint_is_sent_n_times_back_to_back(tmp_path, capsys):
    s1, runs1 = _fly(tmp_path, capsys, 1)
    s2, runs2 = _fly(tmp_path, capsys, 2)
    assert len(runs2) >= 15 and all(n >= 2 for _, n in runs2), runs2[:10]
    # one copy: lockstep answers each boundary faster than the 20 Hz re-send, so most stamps go out once
    assert sum(n == 1 for _, n in runs1) > 0.8 * len(runs1), runs1[:10]
    # the vehicle takes the copy for what it is: the same flight (lockstep, one seed)
    assert s2["in_tube_fraction"] == s1["in_tube_fraction"] and s2["final_error_m"] == s1["final_error_m"]
    assert [t for t, _ in runs2] == [t for t, _ in runs1]


@pytest.mark.parametrize("bad", ["0", "6", "two"])
def test_bad_copies_are_one_line_exit_2(capsys, bad):
    assert main(["fly", "--setpoint-copies", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--setpoint-copies" in err[0], err
