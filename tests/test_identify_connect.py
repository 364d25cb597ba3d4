"""`offboard identify --connect`: the excitation flown on the real bundled simulator process (lockstep, its
truth log on), the scenario written from that flight, the box held, and one-line errors on bad input."""

import contextlib
import io
import json
import os
import tomllib

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.cli import main  # noqa: E402
from offboard.processes.simulator import SimProcess  # noqa: E402


def fly_identify(tmp_path, sim_extra=(), args=(), seed=0, tag="a"):
    """Start the simulator (PX4 flavour, lockstep, instant start-up, mocap-grade estimate noise, truth log),
    run `offboard identify --connect` against it in-process -> (exit code, JSON result, paths, stderr)."""
    truth = tmp_path / f"truth-{tag}.csv"
    out = tmp_path / f"s-{tag}.toml"
    stdout, stderr = io.StringIO(), io.StringIO()
    with SimProcess(autopilot="px4", seed=seed, startup="instant",
                    # lockstep exact under load: a starved worker must not time a boundary out (10 s, not 0.5)
                    extra=["--estimate-noise", "mocap", "--truth-log", str(truth), "--lockstep-timeout", "10",
                           *sim_extra]) as sim, \
            contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["identify", "--connect", sim.url, "--out", str(out), "--truth", str(truth), "--hold", "1",
                     "--json", *args])
    res = json.loads(stdout.getvalue()) if code == 0 else None
    return code, res, out, truth, stderr.getvalue()


@pytest.fixture(scope="module")
def seven(tmp_path_factory):
    """One excitation flight with seed 7: checked in full below, and flown again for the determinism check."""
    return fly_identify(tmp_path_factory.mktemp("seven"), seed=7)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_connect_flies_the_excitation_and_writes_model_w_and_e(seven, tmp_path, capsys):
    code, res, out, truth, err = seven
    assert code == 0, err
    data = tomllib.loads(out.read_text())
    m = data["model"]
    assert m["kind"] in ("double_integrator", "first_order_lag") and np.all(np.asarray(m["delay_s"]) >= 0)
    w_lo, w_hi = np.array(data["disturbance"]["w_lower"]), np.array(data["disturbance"]["w_upper"])
    assert w_lo.shape == (6,) and np.all(w_lo < 0) and np.all(w_hi > 0)
    e_lo, e_hi = np.array(data["estimation"]["e_lower"]), np.array(data["estimation"]["e_upper"])
    # the mocap preset is sigma 1 cm / 2 cm/s per component: E's box is its median +- 5 sigma (the default
    # --sigmas with truth), measured from the flight: 5 sigma within a factor 2, not a blanket
    for i in range(3):
        ep, ev = max(-e_lo[2 * i], e_hi[2 * i]), max(-e_lo[2 * i + 1], e_hi[2 * i + 1])
        assert 0.025 < ep < 0.1, (i, ep)
        assert 0.05 < ev < 0.2, (i, ev)
    # W is the model's part on truth plus the estimator's one-step change at 5 sigma, which the flight measures
    split = res["W_split"]
    assert split["sigmas"] == 5.0
    for ax in "xyz":
        model, w = res["W"]["model_on_truth"][ax], res["W"]["scenario"][ax]
        st = split["estimation"][ax]
        assert 0.0 < st["sigma"][0] < 0.01 and 0.0 < st["sigma"][1] < 0.01 and st["n"] > 1000, st
        assert np.allclose(w["upper"], np.maximum(np.add(model["upper"], st["upper"]), 1e-9))
        assert np.allclose(w["lower"], np.minimum(np.add(model["lower"], st["lower"]), -1e-9))
    ex = res["excitation"]
    assert ex["doublets_flown"] == 6 and ex["doublets_cut"] == 0
    assert ex["max_excursion_m"] <= 1.0
    assert res["flights"][0]["fit_source"] == "truth"
    # x and y fly through the same attitude loop: the same model, and the one chosen beats the double
    # integrator on held-out data
    mx, my = res["models"]["x"], res["models"]["y"]
    assert mx["model"] == my["model"] and abs(mx["delay_s"] - my["delay_s"]) <= 0.011
    assert mx["scores"][mx["model"]]["held"] < 0.7 * mx["scores"]["di"]["held"]
    for ax in "xyz":
        assert res["W"]["scenario"][ax]["held_out_share_inside"] >= 0.98
    # the design's verdict and the tightest X are reported, whatever they are
    d = res["design"]
    assert isinstance(d["accepted"], bool) and (d["accepted"] or d["reason"])
    if d.get("guaranteed_x_lower") is not None:
        gl, gu = np.array(d["guaranteed_x_lower"]), np.array(d["guaranteed_x_upper"])
        assert np.all(gl < e_lo - 0.0) or np.all(gl < 0)
        assert np.all(gu > 0)

    # re-identifying from the flight's own files (the tlog and the truth CSV after it) gives the same scenario
    out2 = tmp_path / "again.toml"
    code = main(["identify", ex["tlog"], str(truth), "--out", str(out2), "--json"])
    again = json.loads(capsys.readouterr().out)
    assert code == 0
    assert again["W"]["scenario"] == res["W"]["scenario"] and again["E"] == res["E"]
    assert tomllib.loads(out2.read_text())["disturbance"] == data["disturbance"]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_connect_is_deterministic_for_a_seed(seven, tmp_path):
    runs = [seven, fly_identify(tmp_path, seed=7, tag="b")]
    for code, _res, _out, _truth, err in runs:
        assert code == 0, err
    (_, a, oa, _, _), (_, b, ob, _, _) = runs
    da, db = tomllib.loads(oa.read_text()), tomllib.loads(ob.read_text())
    assert da["model"] == db["model"]
    assert np.allclose(da["disturbance"]["w_upper"], db["disturbance"]["w_upper"], rtol=1e-6, atol=1e-9)
    assert np.allclose(da["estimation"]["e_upper"], db["estimation"]["e_upper"], rtol=1e-6, atol=1e-9)
    # the same flight frame for frame: the truth logs agree on every 20 ms row both have (after the landing the
    # simulator runs on until it is stopped, for however long that takes)
    ta, tb = (t.read_text().splitlines() for t in (runs[0][3], runs[1][3]))
    n = min(len(ta), len(tb))
    assert n > 2000 and ta[:n] == tb[:n], next(i for i in range(n) if ta[i] != tb[i])


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_doublets_are_cut_to_stay_in_the_box(tmp_path, capsys):
    """A steady wind pushes the axes the doublet leaves alone (acceleration-only setpoints: no position control
    on them): the doublets are cut before the predicted position leaves the box, and the truth stays near it."""
    code, res, out, truth, err = fly_identify(tmp_path, sim_extra=["--wind", "1,0,0", "--drag", "0.3"],
                                              args=["--box", "0.6", "--duration", "0.8", "--rate", "50",
                                                    "--setpoint-copies", "2", "--allow-weak-excitation"])
    assert code == 0, err  # (cut doublets excite little: the W is written only on request)
    ex = res["excitation"]
    # flown as `fly --rate 50 --setpoint-copies 2` would be: each new acceleration setpoint twice back to back
    # (the tlog holds every frame the agent sent; re-sends between periods are in wall time, and a lockstep
    # vehicle's periods pass faster than that)
    assert ex["setpoint_rate_hz"] == 50.0 and ex["setpoint_copies"] == 2
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(out.with_suffix(".tlog")))
    sent = []
    while (m := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        if m.get_srcSystem() != 1 and m.type_mask == 0x0C3F:
            sent.append((m.time_boot_ms, m.afx, m.afy, m.afz))
    per_period: dict = {}
    for tb, *a in sent:
        per_period.setdefault(tb, []).append(tuple(a))
    n = np.array([len(v) for v in per_period.values()])
    assert len(n) > 20 and np.all(n >= 2), np.bincount(n)
    assert all(len(set(v)) == 1 for v in per_period.values())  # copies of one setpoint, not two setpoints
    assert ex["doublets_cut"] >= 1 and len(ex["cut"]) == ex["doublets_cut"]
    assert ex["max_excursion_m"] <= 0.6
    rows = np.loadtxt(truth, delimiter=",", skiprows=2)
    hold = np.array(ex["hold_ned"])
    for axis, _a, t0, t1, _cut in ex["windows"]:
        win = (rows[:, 1] >= t0) & (rows[:, 1] <= t1 + 2000)  # the doublet and 2 s of the hold after it
        dev = np.abs(rows[win, 2:5] - hold)
        assert dev.max() < 0.6 + 0.25, (axis, dev.max())  # the box, plus the autopilot's braking


def test_bad_excitation_options_are_one_line_exit_2(tmp_path, capsys):
    out = str(tmp_path / "s.toml")
    cases = [
        (["identify", "--connect", "udpin:127.0.0.1:9", "--out", out, "--duration", "3"], "--duration"),
        (["identify", "x.tlog", "--connect", "udpin:127.0.0.1:9", "--out", out], "--connect"),
        (["identify", "--out", out], "--connect"),
        (["identify", "x.tlog", "--out", out, "--truth", "t.csv"], "--truth"),
        (["identify", "--connect", "udpin:127.0.0.1:9", "--out", out, "--box", "0"], "--box"),
    ]
    for argv, word in cases:
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and word in err, (argv, err)
    truth = tmp_path / "t.csv"
    truth.write_text("# tubeflight truth log v1\ntime_us,time_boot_ms,n,e,d,vn,ve,vd\n0,0,0,0,0,0,0,0\n")
    code = main(["identify", str(truth), "--out", out])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "truth log" in err
    assert not (tmp_path / "s.toml").exists()
