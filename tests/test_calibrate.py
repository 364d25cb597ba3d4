"""Certified by default: `offboard calibrate` makes a vehicle's profile, `offboard fly` finds it and says whether the
tube is certified on the vehicle it connects to, and an uncertified flight flies with the abort armed.

Against the bundled vehicle (`python -m sim`, lockstep, on loopback), through the real command line in-process."""

from __future__ import annotations

import contextlib
import io
import json
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.cli import main  # noqa: E402
from offboard.processes.simulator import SimProcess  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOCKSTEP = ["--lockstep-timeout", "10"]  # exact under load: a starved worker must not time a boundary out


def run_cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One calibration of the bundled PX4-flavour vehicle into a profile folder of its own."""
    folder = tmp_path_factory.mktemp("profiles")
    with SimProcess(autopilot="px4", seed=3, startup="instant", extra=LOCKSTEP) as sim:
        old = os.environ.get("TUBEFLIGHT_PROFILES")
        os.environ["TUBEFLIGHT_PROFILES"] = str(folder)
        try:
            code, out, err = run_cli(["calibrate", "--connect", sim.url, "--hold", "1", "--json"])
        finally:
            if old is None:
                del os.environ["TUBEFLIGHT_PROFILES"]
            else:
                os.environ["TUBEFLIGHT_PROFILES"] = old
    assert code == 0, err[-3000:]
    return folder, json.loads(out)


@pytest.mark.slow
def test_calibrate_writes_a_certified_profile_with_per_axis_gains_and_the_vehicles_identity(calibrated):
    folder, res = calibrated
    assert res["certified"] is True
    path = Path(res["profile"])
    assert path.parent == folder and path.name == "px4-sys1-7475626566000001.toml"
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    veh = raw["vehicle"]
    assert veh["autopilot"] == "px4" and veh["system_id"] == 1 and veh["uid"] == "7475626566000001"
    assert veh["firmware"] == "1.15.0" and veh["airframe"].startswith("SYS_AUTOSTART")
    assert veh["parameters"]["MPC_XY_P"] == pytest.approx(0.95, rel=1e-6)
    assert set(raw["feedback"]) >= {"x", "y", "z"} and all("k_poles" in raw["feedback"][a] for a in "xyz")
    # the gains are each axis's largest guaranteed margin, and the certificate says so
    for ax in "xyz":
        g = res["gains"][ax]
        best = max(min(c["state_room"], c["input_room"]) for c in g["candidates"])
        assert g["margin"] == pytest.approx(best) and g["fits"]
    text = "\n".join(res["certificate"])
    assert "CERTIFIED" in text and "tightest X the tube guarantees" in text and "does NOT fit" not in text
    from offboard.control.design import TubeDesign

    d = TubeDesign.from_scenario(path)
    d.require_invariant_terminal_set()
    assert d.contains_initial_state(d.scenario.x0)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["tube", "modified"])
def test_fly_finds_the_profile_says_it_is_certified_and_holds_the_tube(calibrated, tmp_path, monkeypatch, controller):
    folder, res = calibrated
    monkeypatch.setenv("TUBEFLIGHT_PROFILES", str(folder))
    with SimProcess(autopilot="px4", seed=11, startup="instant", extra=LOCKSTEP) as sim:
        code, out, err = run_cli(["fly", "--connect", sim.url, "--controller", controller, "--json", "--quiet",
                                  "--strict", "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv")])
    assert code == 0, err[-3000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["certification"]["status"] == "certified" and s["certification"]["abort_outside_x"] is None
    assert s["certification"]["scenario"] == res["profile"]
    assert "the tube is certified on this vehicle" in err
    assert s["outcome"] == "completed" and s["tube"]["tube_held"] and s["tube"]["residual_outside_W"] == 0
    assert s["violations"] == {"state": 0, "input": 0}


@pytest.mark.slow
def test_fly_without_a_profile_is_uncertified_and_arms_the_abort(tmp_path, monkeypatch):
    monkeypatch.setenv("TUBEFLIGHT_PROFILES", str(tmp_path / "none"))
    with SimProcess(autopilot="ardupilot", seed=5, startup="instant", extra=LOCKSTEP) as sim:
        code, out, err = run_cli(["fly", "--connect", sim.url, "--json", "--quiet", "--scenario",
                                  str(ROOT / "offboard" / "scenarios" / "paper.toml"),
                                  "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv")])
    s = json.loads(out.strip().splitlines()[-1])
    assert s["certification"]["status"] == "uncertified" and s["certification"]["abort_outside_x"] == 0.1
    assert "NOT certified on this vehicle" in err and "no [vehicle] section" in err
    assert "abort armed" in err
    assert code in (0, 3), err[-2000:]


@pytest.mark.slow
def test_require_certified_refuses_before_arming_with_exit_2(tmp_path, monkeypatch):
    monkeypatch.setenv("TUBEFLIGHT_PROFILES", str(tmp_path / "none"))
    with SimProcess(autopilot="px4", seed=2, startup="instant", extra=LOCKSTEP) as sim:
        code, out, err = run_cli(["fly", "--connect", sim.url, "--require-certified", "--quiet", "--scenario",
                                  str(ROOT / "offboard" / "scenarios" / "paper.toml"),
                                  "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv")])
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and "--require-certified" in lines[0] and "offboard calibrate" in lines[0]
    from offboard.logs import read_tlog

    armed = [m for m in read_tlog(tmp_path / "f.tlog", ["HEARTBEAT"])
             if m.get_srcSystem() == 1 and m.base_mode & 128]
    assert not armed  # refused before arming


def test_abort_outside_x_takes_off():
    from offboard.cli import build_parser

    p = build_parser()
    assert p.parse_args(["fly", "--abort-outside-x", "off"]).abort_outside_x == -1.0
    assert p.parse_args(["fly", "--abort-outside-x", "0.2"]).abort_outside_x == 0.2
    assert p.parse_args(["fly"]).abort_outside_x is None


def _identity(**changes):
    from offboard.profiles import VehicleIdentity

    base = dict(autopilot="px4", system_id=1, uid=0x7475626566000001, firmware="1.15.0",
                airframe="SYS_AUTOSTART 4001", parameters={"MPC_XY_P": 0.95, "MPC_ACC_HOR": 3.0})
    return VehicleIdentity(**{**base, **changes})


def _profiled_scenario(vehicle):
    from dataclasses import replace

    from offboard.control.scenario import load_scenario

    return replace(load_scenario(None), vehicle=vehicle)


@pytest.mark.parametrize("change, needle", [
    (dict(autopilot="ardupilot"), "made on px4"),
    (dict(system_id=2), "system 2"),
    (dict(uid=0x1234), "board"),
    (dict(firmware="1.16.0"), "firmware 1.16.0"),
    (dict(parameters={"MPC_XY_P": 1.2, "MPC_ACC_HOR": 3.0}), "MPC_XY_P is 1.2"),
    (dict(parameters={"MPC_XY_P": 0.95}), "MPC_ACC_HOR could not be read"),
])
def test_a_changed_vehicle_is_uncertified_and_the_verdict_says_why(change, needle):
    from offboard.profiles import certify

    veh = _identity().as_vehicle_section("2026-01-01T00:00:00Z", "test")
    assert certify(_profiled_scenario(veh), _identity()).certified
    v = certify(_profiled_scenario(veh), _identity(**change))
    assert not v.certified and any(needle in r for r in v.reasons), v.reasons
    assert needle in v.line("s")


def test_the_profile_folder_is_xdg_style(monkeypatch, tmp_path):
    from offboard.profiles import profile_dir

    monkeypatch.delenv("TUBEFLIGHT_PROFILES", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    assert profile_dir() == tmp_path / "cfg" / "tubeflight" / "profiles"
    monkeypatch.setenv("TUBEFLIGHT_PROFILES", str(tmp_path / "mine"))
    assert profile_dir() == tmp_path / "mine"


def test_the_bundled_profiles_are_found_for_the_bundled_vehicle_and_no_other(monkeypatch, tmp_path):
    from offboard.profiles import find_profile

    monkeypatch.setenv("TUBEFLIGHT_PROFILES", str(tmp_path))
    assert find_profile(_identity()) == "bundled-px4.toml"
    assert find_profile(_identity(autopilot="ardupilot")) == "bundled-ardupilot.toml"
    assert find_profile(_identity(uid=0x99)) is None
    assert find_profile(_identity(autopilot="ardupilot", uid=0)) is None  # a real board without a uid
    assert find_profile(_identity(system_id=7)) is None


def test_scenario_per_axis_poles_and_vehicle_section_are_strict():
    from offboard.control.scenario import parse_scenario
    from offboard.errors import ConfigError

    text = (ROOT / "offboard" / "scenarios" / "paper.toml").read_text(encoding="utf-8")
    sc = parse_scenario(tomllib.loads(text.replace("[tube]", "[feedback.z]\nk_poles = [0.6, 0.5]\n\n[tube]")), "t")
    assert sc.axis_k_poles(0) == (0.7, 0.6) and sc.axis_k_poles(2) == (0.6, 0.5)
    from offboard.control.design import TubeDesign

    d = TubeDesign(sc)
    assert not np.allclose(d.axes[0].K, d.axes[2].K)
    for bad, needle in [("[feedback.z]\nk_pole = [0.6, 0.5]\n", "did you mean 'k_poles'"),
                        ("[feedback.w]\nk_poles = [0.6, 0.5]\n", "[feedback] w"),
                        ('[vehicle]\nsystem_id = 1\n', "[vehicle] autopilot: missing"),
                        ('[vehicle]\nautopilot = "px4"\nuid = 12\n', "uid"),
                        ('[vehicle]\nautopilot = "px4"\nsystem_id = 300\n', "system_id")]:
        with pytest.raises(ConfigError) as e:
            parse_scenario(tomllib.loads(text + "\n" + bad), "t")
        assert needle in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_box_plus_forces_is_the_minkowski_sum_of_the_box_and_the_forces_set():
    from offboard.control.design import TubeDesign
    from offboard.control.disturbance import axis_W

    sc = TubeDesign.from_scenario(ROOT / "offboard" / "scenarios" / "bundled-px4.toml").scenario
    assert sc.disturbance.box_plus_forces
    from dataclasses import replace

    box_only = replace(sc, disturbance=replace(sc.disturbance, box_plus_forces=False))
    forces_only = replace(sc, disturbance=replace(sc.disturbance, w_lower=None, w_upper=None, box_plus_forces=False))
    for i in range(3):
        W, B, F = axis_W(sc, i), axis_W(box_only, i), axis_W(forces_only, i)
        for c in np.array([[1, 0], [0, 1], [-1, 0.3], [0.2, -1], [1, 1]], float):
            assert W.support(c) == pytest.approx(B.support(c) + F.support(c), rel=1e-9, abs=1e-12)


@pytest.mark.slow
def test_the_committed_bundled_profile_still_holds_the_bundled_vehicle(tmp_path):
    """Re-identify the bundled vehicle as the committed profile was made (`offboard calibrate --bundled-vehicle px4
    --forces`): its model must be the same, and its W box inside the committed one. If the simulator's physics
    change, remake the profile with that command."""
    out = tmp_path / "again.toml"
    code, res_text, err = run_cli(["calibrate", "--bundled-vehicle", "px4", "--forces", "--profile-out", str(out),
                                   "--json"])
    assert code == 0, err[-3000:]
    new = tomllib.loads(out.read_text(encoding="utf-8"))
    old = tomllib.loads((ROOT / "offboard" / "scenarios" / "bundled-px4.toml").read_text(encoding="utf-8"))
    assert new["model"] == old["model"], "the bundled vehicle's response changed: remake the bundled profiles"
    lo_new, hi_new = np.array(new["disturbance"]["w_lower"]), np.array(new["disturbance"]["w_upper"])
    lo_old, hi_old = np.array(old["disturbance"]["w_lower"]), np.array(old["disturbance"]["w_upper"])
    # lockstep flights repeat to ~1e-8 m; a change of the physics moves W by far more than 0.1 %
    assert np.all(lo_new >= lo_old * 1.001) and np.all(hi_new <= hi_old * 1.001), (lo_new, lo_old, hi_new, hi_old)


@pytest.mark.slow
def test_an_excitation_cut_short_is_not_certified_and_installs_nothing(tmp_path, monkeypatch):
    """Doublets cut short (here a steady wind pushes the vehicle out of a small box; on PX4 a GPS-grade estimate's
    noise does it): the certificate says W was not bounded (its tightest X is then a lower bound), and exit 1
    installs no profile."""
    monkeypatch.setenv("TUBEFLIGHT_PROFILES", str(tmp_path / "profiles"))
    wind = ["--wind", "1,0,0", "--drag", "0.3"]
    with SimProcess(autopilot="px4", seed=4, startup="instant", extra=[*LOCKSTEP, *wind]) as sim:
        code, out, err = run_cli(["calibrate", "--connect", sim.url, "--hold", "1", "--box", "0.6",
                                  "--duration", "0.8", "--json"])
    assert code == 1, err[-3000:]
    res = json.loads(out)
    assert res["certified"] is False and res["profile"].endswith(".refused.toml")
    text = "\n".join(res["certificate"])
    assert "did NOT bound W" in text and "NOT certified" in text and "tightest X" in text
    assert not (tmp_path / "profiles" / "px4-sys1-7475626566000001.toml").exists()
    from offboard.profiles import find_profile

    assert find_profile(_identity()) == "bundled-px4.toml"  # the refused one is never found
