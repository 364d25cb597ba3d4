"""The honest tube's whole loop on the bundled vehicle as it is (its attitude loop): identify from one excitation
flight, design from the result, fly the Monte Carlo over UDP with both controllers, and every one-step residual of
those flights lies in the identified W, every step in the tube, no violation.

Two vehicles: no estimate noise, on the paper's scenario; and the motion-capture-like estimate (sigma 1 cm,
2 cm/s, smooth as an EKF's), on the paper's scenario with K poles (0.8, 0.7) — with the paper's (0.7, 0.6) the
estimator's share of W makes KZ overflow U, which identify reports (and the design then refuses). The mocap loop
is flown again through `offboard netem` (10 % loss, 20 ± 10 ms each way), with the same result."""

import csv
import json
import os
import tomllib
from importlib import resources

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from realtime_lock import alone  # noqa: E402

from offboard.cli import main  # noqa: E402
from offboard.processes.simulator import SimProcess  # noqa: E402


def _base(tmp_path, k_poles) -> list[str]:
    if k_poles is None:
        return []
    text = resources.files("offboard").joinpath("scenarios", "paper.toml").read_text()
    text = text.replace("k_poles = [0.7, 0.6]", f"k_poles = [{k_poles[0]}, {k_poles[1]}]")
    base = tmp_path / "base.toml"
    base.write_text(text)
    return ["--base", str(base)]


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("noise, k_poles", [("off", None), ("mocap", (0.8, 0.7))])
def test_identified_W_holds_every_residual_of_the_udp_monte_carlo(tmp_path, capsys, noise, k_poles):
    truth, out = tmp_path / "truth.csv", tmp_path / "identified.toml"
    with SimProcess(autopilot="px4", seed=1, startup="instant",
                    extra=["--truth-log", str(truth), "--lockstep-timeout", "10",  # lockstep exact under load
                           "--estimate-noise", noise]) as sim:
        code = main(["identify", "--connect", sim.url, "--out", str(out), "--truth", str(truth), "--json",
                     *_base(tmp_path, k_poles)])
    res = json.loads(capsys.readouterr().out)
    assert code == 0 and res["design"]["accepted"], res["design"].get("reason")
    scn = tomllib.loads(out.read_text())
    assert scn["model"]["kind"] == "first_order_lag" and scn["tube"]["method"] == "template"
    if noise == "mocap":  # W carries the estimator's one-step change, E its error: both measured, not zero
        assert res["W_split"]["sigmas"] == 5.0
        assert all(res["W_split"]["estimation"][ax]["sigma"][0] > 1e-4 for ax in "xyz")
        assert np.all(np.abs(scn["estimation"]["e_lower"]) > 0.01)
    code = main(["montecarlo", "--scenario", str(out), "--loop", "udp", "--runs", "2", "--controller", "both",
                 "--estimate-noise", noise, "--strict", "--json"])
    mc = json.loads(capsys.readouterr().out)
    assert code == 0  # --strict: exit 1 if any step left the tube or any residual left W
    assert mc["tube_held"] is True
    for s in mc["controllers"].values():
        assert s["failed_runs"] == 0 and s["state_violations"] == 0 and s["input_violations"] == 0
        assert s["outside_tube"] == 0 and s["residual_outside_W"] == 0
        assert s["residual_steps"] >= 0.9 * s["steps"]  # the residuals were really computed
        assert np.isfinite(s["max_z_gauge"]) and s["max_z_gauge"] <= 1 + 1e-6
    if noise != "mocap":
        return
    # the same loop through offboard netem, 10 % loss and 20 +- 10 ms each way (it reorders too): in lockstep the
    # vehicle holds each boundary until its setpoint arrives, re-sending a lost state, so the guarantee holds
    # on every step and every residual stays in W while a tenth of the datagrams are lost
    code = main(["montecarlo", "--scenario", str(out), "--loop", "udp", "--runs", "1", "--seed", "7",
                 "--controller", "both", "--estimate-noise", noise, "--startup", "instant", "--strict", "--json",
                 "--netem-loss", "10%", "--netem-delay", "20ms", "--netem-jitter", "10ms",
                 "--out", str(tmp_path / "mc")])
    mc = json.loads(capsys.readouterr().out)
    assert code == 0 and mc["tube_held"] is True and mc["netem"]["loss"] == 0.1
    for name, s in mc["controllers"].items():
        assert s["failed_runs"] == 0 and s["state_violations"] == 0 and s["input_violations"] == 0
        assert s["outside_tube"] == 0 and s["residual_outside_W"] == 0 and s["stale_periods"] == 0
        assert s["residual_steps"] >= 0.9 * s["steps"]
        assert 0.05 < s["worst_loss_fraction"] < 0.15  # the link really lost a tenth of the vehicle's messages
        flight = json.loads((tmp_path / "mc" / f"{name}-7" / "summary.json").read_text())
        lost = flight["netem"]["counters"]
        assert lost["forward"]["dropped_loss"] > 0 and lost["reverse"]["dropped_loss"] > 0
        assert flight["sim_stats"]["lockstep_misses"] == 0 and flight["sim_stats"]["lockstep_resends"] > 0


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_identified_in_lockstep_holds_when_flown_in_real_time(tmp_path, capsys):
    """Identified in lockstep, flown in real time by `offboard fly` (take-off, transit, the hand-over in zero
    acceleration that the model's delay and lag ask for, the tube): the tube held on every step and every one-step
    residual lay in the identified W. In real time the vehicle applies a setpoint as it arrives, as in lockstep at
    the boundary it answers; without that or without the hand-over, residuals left W. W holds the link's timing
    (--link-jitter 4 ms, within the design's budget of ~7 ms): without it, the lockstep W (z: 0.5 mm, 8.6 mm/s)
    had no room for the first command, a jump of ~0.9 m/s² from the hand-over's zero, taking effect a few ms off
    the age given, and that first residual was 1.0-1.4 of W on z in about a third of the runs on a loaded
    machine."""
    truth, out = tmp_path / "truth.csv", tmp_path / "identified.toml"
    with SimProcess(autopilot="px4", seed=1, startup="instant",
                    extra=["--truth-log", str(truth), "--lockstep-timeout", "10"]) as sim:
        code = main(["identify", "--connect", sim.url, "--out", str(out), "--truth", str(truth), "--json",
                     "--link-jitter", "0.004"])
    res = json.loads(capsys.readouterr().out)
    assert code == 0 and res["design"]["accepted"], res["design"].get("reason")
    scn = tomllib.loads(out.read_text())
    assert scn["disturbance"]["link_jitter_s"] == 0.004 and min(res["W_link_half_widths"]) > 0
    assert max(scn["model"]["delay_s"]) > 0 or max(np.atleast_1d(scn["model"]["tau_s"])) > 0  # a hand-over is due
    with alone(), SimProcess(autopilot="px4", seed=2, startup="instant", lockstep=False) as sim:
        # the real-time flight alone under xdist (its figures depend on the CPU it gets); the lockstep
        # identification above may share the machine
        code = main(["fly", "--connect", sim.url, "--scenario", str(out), "--json", "--quiet", "--strict",
                     "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "steps.csv")])
    cap = capsys.readouterr()
    s = json.loads(cap.out)
    outside = s["tube"]["residual_outside_W"]
    assert code == (1 if outside else 0), (s["outcome_line"], cap.err[-1500:])  # --strict: 1 if not held
    assert s["outcome"] == "completed" and s["violations"] == {"state": 0, "input": 0}, s["outcome_line"]
    assert s["in_tube_fraction"] == 1.0 and s["tube"]["residual_steps"] >= 90, s["tube"]
    lo, hi = np.array(scn["disturbance"]["w_lower"]), np.array(scn["disturbance"]["w_upper"])
    with open(tmp_path / "steps.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "tube" and r["w0"] != "nan"]
    w = np.array([[float(r[f"w{k}"]) for k in range(6)] for r in rows])
    out_rows = [k for k in range(len(w)) if np.any(w[k] < lo - 1e-9) or np.any(w[k] > hi + 1e-9)]
    assert len(out_rows) == outside == 0, (out_rows, s["outcome_line"])  # every residual in W
    assert code == 0 and s["tube"]["tube_held"] and s["tube"]["link_jitter_covered_s"] == 0.004
    assert "hand-over: zero acceleration" in cap.err
    assert s["tube_phase"]["warm_step_ms"] > 0  # the controller did its first step's work during the transit
    assert s["tube"]["age_s"]["p50"] > 0  # the clock map gives each state its age (the link's ~1-3 ms)
