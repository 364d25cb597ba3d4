"""`offboard identify`: models, W and E from the flights recorded against the real autopilots (the repository's
sibling folder shared/flights/, skipped when absent; .xz decompressed into tmp_path), from a synthetic flight of
a known model written as a real tlog (pymavlink wire format), and one-line errors on bad input."""

import json
import lzma
import os
import shutil
import struct
import tomllib
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from offboard.cli import main  # noqa: E402
from offboard.control.scenario import load_scenario  # noqa: E402

FLIGHTS = Path(__file__).resolve().parents[2] / "shared" / "flights"
PX4 = FLIGHTS / "px4-1.15-sih"
AP = FLIGHTS / "arducopter-4.7-sitl"
needs_flights = pytest.mark.skipif(not (PX4 / "doublets.tlog").is_file() or not (AP / "doublets.tlog").is_file(),
                                   reason=f"recorded flights not found in {FLIGHTS}")
ACCEL_ONLY = 0x0C3F
POSITION_ONLY = 0x0DF8


def identify(capsys, *args):
    """Run `offboard identify ... --json` in-process -> (exit code, parsed JSON or None, stderr)."""
    code = main(["identify", *map(str, args), "--json"])
    out = capsys.readouterr()
    return code, (json.loads(out.out) if code == 0 else None), out.err


def unxz(src: Path, dst: Path) -> Path:
    with lzma.open(src) as f, open(dst, "wb") as g:
        shutil.copyfileobj(f, g)
    return dst


def check_common(res, out: Path):
    """Every identification: a loadable scenario with W as written, coverage reported, a design verdict."""
    sc = load_scenario(out)
    d = sc.disturbance
    assert d.w_lower is not None and d.w_upper is not None and np.all(d.w_lower < 0) and np.all(d.w_upper > 0)
    for i, ax in enumerate("xyz"):
        s = res["W"]["scenario"][ax]
        assert np.allclose([d.w_lower[2 * i], d.w_lower[2 * i + 1]], s["lower"], rtol=1e-5)
        assert s["n_held_out"] > 50 and s["held_out_share_inside"] is not None
        assert 0.0 <= s["held_out_share_inside"] <= 1.0
        assert res["models"][ax]["model"] in ("di", "di+delay", "lag", "lag+delay")
    base = load_scenario(None)  # --base default: the paper's X, U, x0, Q, P, N, K are kept
    assert np.array_equal(sc.x_lower, base.x_lower) and np.array_equal(sc.u_upper, base.u_upper)
    assert np.array_equal(sc.x0, base.x0) and sc.N == base.N and sc.k_poles == base.k_poles
    dz = res["design"]
    assert isinstance(dz["accepted"], bool)
    if not dz["accepted"]:
        assert dz["reason"] and dz["feasibility"]  # why not, and what would make it feasible
    gl, gu = np.array(dz["guaranteed_x_lower"]), np.array(dz["guaranteed_x_upper"])
    assert np.all(gl < 0) and np.all(gu > 0)


# ------------------------------------------------------------------------------------------------ recorded
@pytest.mark.slow
@needs_flights
def test_px4_ulog_and_tlog_give_scenarios(tmp_path, capsys):
    ulg = unxz(PX4 / "doublets.ulg.xz", tmp_path / "doublets.ulg")
    code, res, err = identify(capsys, ulg, "--out", tmp_path / "px4_ulog.toml")
    assert code == 0, err
    check_common(res, tmp_path / "px4_ulog.toml")
    assert res["flights"][0]["fit_source"] == "truth"  # SIH's ground truth, not the noisy EKF2 estimate
    assert res["E"] is not None
    for ax in "xy":  # EKF2's horizontal error is of the order of 0.1 m (README of the flights)
        lo, hi = res["E"][ax]["lower"], res["E"][ax]["upper"]
        assert 0.02 < max(-lo[0], hi[0]) < 1.0
    # on the estimate, the one-step residual is mostly estimator noise: W much larger than on truth
    assert res["W"]["scenario"]["y"]["upper"][0] > 3 * res["W"]["truth_di"]["y"]["upper"][0]

    code, res_t, err = identify(capsys, PX4 / "doublets.tlog", "--out", tmp_path / "px4_tlog.toml")
    assert code == 0, err
    check_common(res_t, tmp_path / "px4_tlog.toml")
    assert res_t["E"] is None and res_t["flights"][0]["fit_source"] == "estimate"
    # the same flight: the tlog's and the ULog's empirical W of the estimate agree within a factor of 2; the
    # ULog's written W (the model on truth plus EKF2's one-step change at 5 sigma) is no smaller than either
    assert res["W_split"] is not None and res_t["W_split"] is None
    for ax in "xyz":
        a, b = res_t["W"]["scenario"][ax]["upper"][1], res["W"]["estimate_empirical"][ax]["upper"][1]
        assert 0.5 < a / b < 2.0
        assert res["W"]["scenario"][ax]["upper"][1] >= 0.9 * max(a, b)


@pytest.mark.slow
@needs_flights
def test_px4_same_flight_tlog_setpoints_ulog_truth(tmp_path, capsys):
    ulg = unxz(PX4 / "doublets.ulg.xz", tmp_path / "doublets.ulg")
    code, only, err = identify(capsys, ulg, "--out", tmp_path / "u.toml")
    assert code == 0, err
    code, res, err = identify(capsys, PX4 / "doublets.tlog", ulg, "--same-flight", "--out", tmp_path / "m.toml")
    assert code == 0, err
    check_common(res, tmp_path / "m.toml")
    assert len(res["flights"]) == 1 and res["flights"][0]["fit_source"] == "truth"
    assert res["flights"][0]["setpoint_resolution_s"] == 0.0  # the tlog's exact switch times
    # the ULog's ±48 ms switch times were part of its residual: exact times shrink W on truth (measured: on x
    # from 0.14 to 0.09 m/s; y's extent comes from elsewhere and stays 0.125)
    def w_v(r):
        return sum(r["W"]["truth_di"][ax]["upper"][1] for ax in "xy")

    assert w_v(res) < 0.9 * w_v(only)
    code = main(["identify", str(PX4 / "doublets.tlog"), "--same-flight", "--out", str(tmp_path / "x.toml")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--same-flight" in err


@pytest.mark.slow
@needs_flights
def test_ardupilot_bin_lag_beats_double_integrator(tmp_path, capsys):
    binf = unxz(AP / "doublets.BIN.xz", tmp_path / "doublets.BIN")
    code, res, err = identify(capsys, binf, "--out", tmp_path / "ap_bin.toml")
    assert code == 0, err
    check_common(res, tmp_path / "ap_bin.toml")
    assert res["flights"][0]["fit_source"] == "truth"  # SIM2
    for ax in "xy":
        m = res["models"][ax]
        s = m["scores"]
        # the lag explains most of the double integrator's error, on held-out data
        assert s["lag"]["held"] < 0.6 * s["di"]["held"]
        assert m["model"] != "di"
        # measured: a lag alone fits tau ~ 0.24 s; lag + delay fits tau ~ 0.12 s after ~ 0.15 s (the flights'
        # README's rough "tau ~ 0.15 s" is the order, not the figure)
        assert 0.15 < s["lag"]["tau_s"] < 0.35
        assert 0.05 < s["lag+delay"]["tau_s"] < 0.2 and 0.05 < s["lag+delay"]["delay_s"] < 0.25
        # the double integrator's one-period error reaches ~1.9 m/s^2 (0.19 m/s per 0.1 s)
        assert 0.12 < res["W"]["truth_di"][ax]["upper"][1] < 0.3
    # ArduPilot's estimate is quiet: E is centimetres
    for ax in "xyz":
        lo, hi = res["E"][ax]["lower"], res["E"][ax]["upper"]
        assert max(-lo[0], hi[0]) < 0.1 and max(-lo[1], hi[1]) < 0.1


@pytest.mark.slow
@needs_flights
def test_ardupilot_tlog_gives_scenario(tmp_path, capsys):
    code, res, err = identify(capsys, AP / "doublets.tlog", "--out", tmp_path / "ap_tlog.toml")
    assert code == 0, err
    check_common(res, tmp_path / "ap_tlog.toml")
    for ax in "xy":
        s = res["models"][ax]["scores"]
        assert min(s["lag"]["held"], s["di+delay"]["held"]) < 0.6 * s["di"]["held"]


@pytest.mark.slow
@needs_flights
def test_report_text_and_design_verdict(tmp_path, capsys):
    """In-process, through the entry point (the report is the subject, not the interpreter's start)."""
    code = main(["identify", str(AP / "doublets.tlog"), "--out", str(tmp_path / "s.toml")])
    out = capsys.readouterr()
    assert code == 0, out.err
    for word in ("model per axis", "held-out", "W, one-step residual set", "design:", "tightest X"):
        assert word in out.out
    assert "KZ ⊄ U" in out.out or "design: ACCEPTED" in out.out
    text = (tmp_path / "s.toml").read_text()
    assert "w_lower" in text and "[feedback]" in text and "Identified by" in text
    tomllib.loads(text)


# ------------------------------------------------------------------------------------------------ synthetic
def write_synthetic_tlog(path: Path, tau=0.2, noise=0.05, seed=1, accel=True, dt=0.1):
    """A flight of a known vehicle as a real tlog: per axis a double integrator whose acceleration follows the
    command through a first-order lag tau, plus an acceleration disturbance uniform in [-noise, noise] held
    for dt on a grid aligned with each doublet's start (so the true one-step residual lies in the box
    |w_p| <= noise dt^2 / 2, |w_v| <= noise dt). Take-off to 3 m, then position hold (a PD loop of the autopilot)
    between doublets of +a 1 s, -a 2 s, +a 1 s; LOCAL_POSITION_NED at 50 Hz, setpoints at 20 Hz, no link delay."""
    rng = np.random.default_rng(seed)
    veh = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    h = 0.001
    t0_wall = 1.7e9
    plan = []  # (t_start, t_end, axis, amplitude) in seconds from boot
    t = 10.0  # take-off to 3 m first
    for ax, a in ((0, 0.5), (0, 1.0), (1, 0.5), (1, 1.0), (2, 0.5), (0, -0.8), (1, -0.8), (2, -0.5)):
        plan.append((t, t + 4.0, ax, a))
        t += 8.0
    T = t + 2.0
    p, v, acc = np.zeros(3), np.zeros(3), np.zeros(3)
    frames = []
    n_steps = int(round(T / h))
    dist = np.zeros(3)
    for k in range(n_steps):
        tb = k * h
        seg = next((s for s in plan if s[0] <= tb < s[1]), None)
        if seg is not None:
            s0, _, ax, a = seg
            rel = tb - s0
            u = np.zeros(3)
            u[ax] = a if rel < 1.0 or rel >= 3.0 else -a
            if k % int(round(dt / h)) == int(round(s0 / h)) % int(round(dt / h)):
                dist = rng.uniform(-noise, noise, 3)
        else:
            u = -2.0 * (p - [0.0, 0.0, 3.0]) - 2.5 * v  # the autopilot's position hold at 3 m (not logged)
            dist = np.zeros(3)
        if k % 50 == 0:  # setpoints at 20 Hz
            if seg is not None and accel:
                ned = np.array([u[0], u[1], -u[2]])
                m = gcs.set_position_target_local_ned_encode(int(tb * 1e3), 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                             ACCEL_ONLY, 0, 0, 0, 0, 0, 0, *ned, 0, 0)
            else:
                m = gcs.set_position_target_local_ned_encode(int(tb * 1e3), 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                             POSITION_ONLY, 0, 0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0)
            frames.append((tb, m.pack(gcs)))
        if k % 20 == 0:  # LOCAL_POSITION_NED at 50 Hz, NED
            m = veh.local_position_ned_encode(int(round(tb * 1e3)), p[0], p[1], -p[2], v[0], v[1], -v[2])
            frames.append((tb, m.pack(veh)))
        al = np.exp(-h / tau)
        a_next = u + (acc - u) * al
        a_int = u * h + (acc - u) * tau * (1 - al)  # exact integral of the lagged acceleration over h
        a_lev = u * h * h / 2 + (acc - u) * tau * (h - tau * (1 - al))  # int (h - s) a(s) ds
        p = p + v * h + a_lev + dist * h * h / 2
        v = v + a_int + dist * h
        acc = a_next
    frames.sort(key=lambda f: f[0])
    with open(path, "wb") as f:
        for tb, buf in frames:
            f.write(struct.pack(">Q", int(round((t0_wall + tb) * 1e6))) + buf)
    return path


@pytest.mark.slow
def test_synthetic_flight_recovers_tau_and_covers_w(tmp_path, capsys):
    tau, noise, dt = 0.2, 0.05, 0.1
    log = write_synthetic_tlog(tmp_path / "synthetic.tlog", tau=tau, noise=noise, dt=dt)
    code, res, err = identify(capsys, log, "--out", tmp_path / "s.toml")
    assert code == 0, err
    true_box = np.array([noise * dt * dt / 2, noise * dt])
    for ax in "xyz":
        m = res["models"][ax]
        assert m["model"] in ("lag", "lag+delay"), m
        assert abs(m["tau_s"] - tau) <= 0.1 * tau, m
        assert m["delay_s"] <= 0.02
        s = res["W"]["chosen"][ax]  # the identified model's W covers the true bound ...
        assert np.all(-np.array(s["lower"]) >= true_box) and np.all(np.array(s["upper"]) >= true_box), s
        assert np.all(np.array(s["upper"]) < 3 * true_box)  # ... and is of its size, not a blanket
        assert s["held_out_share_inside"] >= 0.995
        assert m["scores"]["lag"]["held"] < m["scores"]["di"]["held"]
    check_common(res, tmp_path / "s.toml")


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.slow
def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    code = main(["identify", str(tmp_path / "missing.tlog"), "--out", str(tmp_path / "s.toml")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "not found" in err

    junk = tmp_path / "notes.txt"
    junk.write_text("this is not a flight log\n" * 10)
    code = main(["identify", str(junk), "--out", str(tmp_path / "s.toml")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "not a flight log" in err

    hold_only = write_synthetic_tlog(tmp_path / "hold.tlog", accel=False)
    code = main(["identify", str(hold_only), "--out", str(tmp_path / "s.toml")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "no acceleration setpoints" in err
    assert not (tmp_path / "s.toml").exists()

    code = main(["identify", str(AP / "fly-takeoff-cancelled.tlog"), "--out", str(tmp_path / "s.toml")]) \
        if (AP / "fly-takeoff-cancelled.tlog").is_file() else None
    if code is not None:  # zero-acceleration setpoints streamed on the ground: nothing was flown on them
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and "on the ground" in err

    code = main(["identify", str(hold_only), "--out", str(tmp_path / "s.toml"), "--coverage", "1.5"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1


@pytest.mark.slow
def test_quiet_vehicle_design_accepts(tmp_path, capsys):
    """A vehicle that tracks u almost at once (tau 5 ms) with a small disturbance: the double integrator's W is
    small, the design on the written scenario accepts, and the guaranteed X lies inside the paper's X."""
    from offboard.control.design import TubeDesign

    log = write_synthetic_tlog(tmp_path / "quiet.tlog", tau=0.005, noise=0.05, seed=3)
    code, res, err = identify(capsys, log, "--out", tmp_path / "q.toml")
    assert code == 0, err
    assert res["design"]["accepted"], res["design"]["reason"]
    for ax in "xyz":
        m = res["models"][ax]
        assert m["tau_s"] + m["delay_s"] <= 0.02, m  # a 5 ms lag: at most a few ms of lag or delay
        assert res["W"]["scenario"][ax]["upper"][1] < 0.03
    sc = load_scenario(tmp_path / "q.toml")
    TubeDesign(sc)  # what `offboard design --scenario` builds
    gl, gu = np.array(res["design"]["guaranteed_x_lower"]), np.array(res["design"]["guaranteed_x_upper"])
    assert np.all(gl > sc.x_lower) and np.all(gu < sc.x_upper)
