"""tlog in the standard format (read back by pymavlink itself) and the per-step CSV."""

import os
import struct

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.logs import StepLog, TlogWriter, read_steps, read_tlog


def test_tlog_is_read_back_by_pymavlink(tmp_path):
    path = tmp_path / "f.tlog"
    w = TlogWriter(path)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = []
    for i in range(5):
        m = mavlink.MAVLink_local_position_ned_message(100 * i, 0.1 * i, 0.0, -2.0, 0.0, 0.0, 0.0)
        buf = m.pack(mav)
        mav.seq += 1
        frames.append(buf)
        w.write(buf, t_unix_s=1_700_000_000.0 + i)
    w.close()
    raw = path.read_bytes()
    assert len(raw) == sum(8 + len(f) for f in frames)
    assert struct.unpack(">Q", raw[:8])[0] == 1_700_000_000 * 1_000_000  # big-endian microseconds
    os.environ["MAVLINK20"] = "1"
    mlog = mavutil.mavlink_connection(str(path))
    got = []
    while (m := mlog.recv_match(type="LOCAL_POSITION_NED")) is not None:
        got.append((m.time_boot_ms, round(m.x, 5), mlog.timestamp))
    assert [g[0] for g in got] == [0, 100, 200, 300, 400]
    assert got[2][1] == 0.2 and abs(got[3][2] - 1_700_000_003.0) < 1e-3
    assert [m.time_boot_ms for m in read_tlog(path, ["LOCAL_POSITION_NED"])] == [0, 100, 200, 300, 400]


def test_step_csv_is_flushed_per_row(tmp_path):
    path = tmp_path / "steps.csv"
    log = StepLog(path)
    x = np.arange(6) / 10
    log.write(1200, "tube", "optimal", True, -0.01, 0.0012, x, x * 0.5, [0.1, 0.2, 0.3], [0.05, 0.1, 0.1],
              [0, 0, 0], [0.1, 0.2, -0.3])
    d = read_steps(path)  # read while still open: nothing lost to buffering
    assert d["time_boot_ms"].tolist() == [1200]
    assert np.allclose(d["K_dx"][0], [0.05, 0.1, 0.2])
    assert np.isclose(d["solve_time_ms"][0], 1.2)
    assert d["in_tube"].tolist() == [True] and d["status"] == ["optimal"]
    log.close()


def test_step_log_keeps_the_one_step_residual(tmp_path):
    """steps.csv carries each step's residual w (x̂ - A x̂ - B u of the period before) beside x and u, so the
    share outside W can be measured from the log; a step without one (the first, a stale period) has none."""
    import numpy as np

    from offboard.logs import StepLog, read_steps

    log = StepLog(tmp_path / "steps.csv")
    z6, z3 = [0.0] * 6, [0.0] * 3
    log.write(100, "tube", "optimal", True, -0.1, 1e-4, z6, z6, z3, z3, z3, z3)
    w = [0.001, -0.02, 0.0, 0.03, -0.0005, 0.004]
    log.write(200, "tube", "optimal", True, -0.1, 1e-4, z6, z6, z3, z3, z3, z3, residual=w)
    log.close()
    st = read_steps(tmp_path / "steps.csv")
    assert np.all(np.isnan(st["w"][0])) and np.allclose(st["w"][1], w)
