"""Hostile and random values for every numeric flag of `offboard fly`, `demo`, `montecarlo` and `python -m sim`
(and `offboard sim`, which passes them through), and for every scenario key: each bad value is refused with
exit code 2 and ONE line on stderr naming the flag or key, never a traceback, and before anything is armed.

Most cases run in-process (the parsers, `main(argv)`, `parse_scenario`); a few run the real command lines
as subprocesses, `fly` against a real simulator process whose GCS heartbeats must never show it armed.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import io
import math
import os
import re
import signal
import socket
import sys
import tomllib
from importlib import resources
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import offboard
from offboard.cli import build_parser
from offboard.cli import main as offboard_main
from offboard.control.scenario import load_scenario, parse_scenario
from offboard.errors import ConfigError
from offboard.processes.simulator import SimProcess

ROOT = Path(__file__).resolve().parents[1]
# random examples per property test: modest in the suite; FUZZ_INPUTS_EXAMPLES=1000 for a long search
EXAMPLES = int(os.environ.get("FUZZ_INPUTS_EXAMPLES", "100"))
CODE = Path(offboard.__file__).resolve().parents[1]  # the tree under test (its subprocesses run the same code)

HOSTILE = ["nan", "NaN", "inf", "-inf", "+inf", "1e308", "-1e308", "1e309", "", " ", "abc", "1,2", "0x10", "1e",
           "--", "9" * 350, "9" * 5000, "x" * 100_000, "\u0663", "\uff11\uff10",
           "1\n2", "\x00", "\u202e5", "5 5", "True"]
# flags checked elsewhere than in their type: --mqtt-rate is checked (exit 2, before arming) when --mqtt is given
CHECKED_LATER = {"--mqtt-rate"}


def _subparser(name: str):
    parser = build_parser()
    for a in parser._actions:
        choices = getattr(a, "choices", None)
        if isinstance(choices, dict) and name in choices:  # the subparsers action
            return choices[name]
    raise AssertionError(name)


def _sim_parser():
    from sim.__main__ import build_parser as sim_build_parser

    return sim_build_parser()


def _offboard_commands():
    sub = next(a for a in build_parser()._actions if getattr(a, "choices", None) and "fly" in a.choices)
    return [c for c in sub.choices if c != "sim"]  # `offboard sim` passes everything to python -m sim


PARSERS = {**{c: _subparser(c) for c in _offboard_commands()}, "sim": _sim_parser()}


def numeric_flags(parser) -> dict:
    """option -> its type for every flag that takes one value parsed by a type (not choices, not store_true)."""
    out = {}
    for a in parser._actions:
        if a.option_strings and a.nargs != 0 and a.type is not None and not a.choices:
            out[a.option_strings[-1]] = a.type
    return out


def parse_one(parser, argv):
    """(exit code or None, stderr, namespace) of parser.parse_args(argv), in-process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            return None, err.getvalue(), parser.parse_args(argv)
        except SystemExit as exc:
            return exc.code, err.getvalue(), None


def assert_one_line_exit_2(code, err, *words):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (code, err[:300])
    assert len(lines) == 1 and "Traceback" not in err, err[:2000]
    for w in words:
        assert w in lines[0], (w, lines[0][:300])


def _declared(t):
    return getattr(t, "lo", None), getattr(t, "hi", None)


@pytest.mark.parametrize("command", sorted(PARSERS))
def test_every_numeric_flag_has_a_checked_type(command):
    flags = numeric_flags(PARSERS[command])
    raw = sorted(f for f, t in flags.items() if t in (int, float) and f not in CHECKED_LATER)
    assert not raw, f"{command}: numeric flags without a range check: {raw}"


def _flag_cases():
    for command in ("fly", "demo", "montecarlo", "sim"):
        for flag, _t in numeric_flags(PARSERS[command]).items():
            if flag not in CHECKED_LATER:
                yield command, flag


@pytest.mark.parametrize("command, flag", list(_flag_cases()))
def test_hostile_values_are_one_line_exit_2(command, flag):
    parser = PARSERS[command]
    for value in HOSTILE:
        code, err, ns = parse_one(parser, [f"{flag}={value}"])
        assert ns is None, f"{command} {flag}={value[:40]!r} was accepted: {getattr(ns, flag[2:].replace('-', '_'))}"
        assert_one_line_exit_2(code, err, flag)


# the flags' cases with the physical range each flag must at least enforce: (lowest allowed, highest allowed)
# (a vanishing hold or speed-up is as bad as zero: the flight ends at once, or the vehicle's clock never moves;
# the simulator alone may run unpaced, up to 1e9 x real time, as bench_sim_udp.py does)
ENVELOPE = {
    ("fly", "--stale-timeout"): (0.05, 60.0), ("fly", "--altitude"): (0.1, 1e4), ("fly", "--hold"): (0.01, 1e6),
    ("fly", "--rate"): (10.0, 1e4), ("demo", "--duration"): (0.01, 1e6), ("demo", "--altitude"): (0.1, 1e4),
    ("demo", "--speedup"): (1e-3, 1e4), ("montecarlo", "--duration"): (0.01, 1e6), ("montecarlo", "--runs"): (1, 1e7),
    ("sim", "--speedup"): (1e-3, 1e9), ("sim", "--duration"): (1e-9, 1e9), ("sim", "--lockstep-period"): (1e-9, 100),
    ("sim", "--random-hold"): (1e-4, 100), ("sim", "--drag"): (0, 1e3), ("sim", "--start-yaw"): (-720, 720),
}


@pytest.mark.parametrize("command, flag, value", [
    ("fly", "--stale-timeout", "0"), ("fly", "--stale-timeout", "-1"), ("fly", "--altitude", "-5"),
    ("fly", "--altitude", "0"), ("fly", "--hold", "0"), ("fly", "--rate", "5"), ("fly", "--rate", "1e9"),
    ("demo", "--duration", "0"), ("demo", "--duration", "-3"), ("demo", "--speedup", "0"), ("demo", "--seed", "-1"),
    ("montecarlo", "--duration", "0"), ("montecarlo", "--runs", "0"), ("montecarlo", "--seed", "-1"),
    ("sim", "--lockstep-period", "1e308"), ("sim", "--duration", "1e308"), ("sim", "--random-hold", "0"),
    ("sim", "--drag", "1e308"), ("sim", "--start-yaw", "1e308"), ("sim", "--seed", "-1"), ("sim", "--instance", "-1"),
])
def test_out_of_range_values_name_the_range_and_unit(command, flag, value):
    code, err, _ = parse_one(PARSERS[command], [f"{flag}={value}"])
    assert_one_line_exit_2(code, err, flag)
    assert re.search(r"[\[(].*,.*[\])]", err), err  # the allowed range is in the message


NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(min_value=-1e4, max_value=1e4).map(lambda v: f"{v:g}"),
    st.integers(min_value=-10**12, max_value=10**12).map(str),
    st.text(max_size=30),
    st.sampled_from(HOSTILE[:16]),
)


@pytest.mark.slow  # ~4.5 s of parsed command lines
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=st.sampled_from(list(_flag_cases())), text=NUMBERS)
def test_random_values_are_refused_or_finite_and_in_range(case, text):
    command, flag = case
    parser = PARSERS[command]
    t = numeric_flags(parser)[flag]
    code, err, ns = parse_one(parser, [f"{flag}={text}"])
    if ns is None:
        assert_one_line_exit_2(code, err, flag)
        return
    v = getattr(ns, flag[2:].replace("-", "_"))
    v = v[-1] if isinstance(v, list) else v  # action="append"
    lo, hi = _declared(t)
    assert lo is not None, f"{command} {flag}: its type declares no range"
    for x in (v if isinstance(v, tuple) else (v,)):  # a triple like n,e,d: each entry
        assert isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x), (flag, text, v)
        assert lo <= x <= hi, (flag, text, v, lo, hi)
    if (command, flag) in ENVELOPE:
        elo, ehi = ENVELOPE[(command, flag)]
        assert elo <= v <= ehi, f"{command} {flag}={text!r} accepted {v}, outside the safe range [{elo}, {ehi}]"


@pytest.mark.parametrize("argv, flag", [
    (["fly", "--stale-timeout", "nan"], "--stale-timeout"), (["fly", "--stale-timeout", "0"], "--stale-timeout"),
    (["fly", "--altitude=-5"], "--altitude"), (["fly", "--hold", "nan"], "--hold"),
    (["fly", "--rate", "nan"], "--rate"),
    (["fly", "--reference", "nan,0,0"], "--reference"), (["fly", "--origin-ned", "1,inf,-2"], "--origin-ned"),
    (["demo", "--duration", "nan"], "--duration"), (["demo", "--altitude", "inf"], "--altitude"),
    (["montecarlo", "--duration", "nan"], "--duration"), (["montecarlo", "--runs", "1e308"], "--runs"),
    (["tune", "--out", "o", "--steps", "nan"], "--steps"), (["netem", "--listen", "127.0.0.1:1", "--target",
                                                             "127.0.0.1:2", "--duration", "nan"], "--duration"),
])
def test_main_returns_2_with_one_line(argv, flag, capsys):
    code = offboard_main(argv)
    assert_one_line_exit_2(code, capsys.readouterr().err, flag)


@pytest.mark.timeout(60)
def test_mqtt_rate_is_checked_before_anything_starts(tmp_path, capsys):
    """--mqtt-rate is checked with --mqtt (it means nothing without): one line, exit 2, before connecting."""
    from sim.__main__ import main as sim_main

    for rate in ("nan", "inf", "0", "-1", "1e308"):
        code = offboard_main(["fly", "--connect", f"udpin:127.0.0.1:{_free_udp_port()}", "--mqtt", "mqtt://127.0.0.1:1",
                              "--mqtt-rate", rate, "--tlog", str(tmp_path / "f.tlog"),
                              "--steps", str(tmp_path / "s.csv")])
        assert_one_line_exit_2(code, capsys.readouterr().err, "--mqtt-rate")
        code = sim_main(["--udp-listen", f"127.0.0.1:{_free_udp_port()}",
                         "--udp-remote", f"127.0.0.1:{_free_udp_port()}",
                         "--gcs-listen", "off", "--tcp", "off", "--mqtt", "mqtt://127.0.0.1:1", "--mqtt-rate", rate])
        assert_one_line_exit_2(code, capsys.readouterr().err, "--mqtt-rate")


@pytest.mark.timeout(30)
def test_tune_iteration_range_is_checked_before_it_is_built(tmp_path, capsys):
    code = offboard_main(["tune", "--out", str(tmp_path / "o"), "--z-iterations", "0..99999999999"])
    assert_one_line_exit_2(code, capsys.readouterr().err, "--z-iterations", "0..50")


@pytest.mark.parametrize("flag, value", [
    ("--start-ned", "nan,0,0"), ("--start-ned", "1e308,0,-1"), ("--start-ned", "1,2"), ("--start-ned", "abc"),
    ("--wind", "inf,0,0"), ("--wind", "1e6,0,0"), ("--wall-point", "0,-1e308,0"), ("--home", "91,0,0"),
    ("--home", "nan,8,488"), ("--start-ned", "x" * 10000), ("--start-ned", "\u0663,0,0"),
])
def test_sim_vector_flags_refused_before_the_vehicle_starts(flag, value):
    from sim.__main__ import config_from_args

    ns = _sim_parser().parse_args([f"{flag}={value}", "--wall-normal=0,1,0"] if flag == "--wall-point" else
                                  [f"{flag}={value}"])
    with pytest.raises(ValueError) as e:
        config_from_args(ns)
    msg = str(e.value)
    assert flag in msg and "\n" not in msg and len(msg) < 400, msg


# ------------------------------------------------------------------------------------------- scenario keys
def _paper(name="paper.toml") -> dict:
    return tomllib.loads(resources.files("offboard").joinpath("scenarios", name).read_text())


def _leaves(d, path=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, path + (k,))
        elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            for i, e in enumerate(v):
                yield from _leaves(e, path + (k, i))
        else:
            yield path + (k,)


def _set(d, path, value):
    d = copy.deepcopy(d)
    t = d
    for k in path[:-1]:
        t = t[k]
    t[path[-1]] = value
    return d


SCENARIOS = {name: _paper(name) for name in ("paper.toml", "slanted_wall.toml", "paper_table.toml")
             if resources.files("offboard").joinpath("scenarios", name).is_file()}
KEY_CASES = sorted({(name, path) for name, data in SCENARIOS.items() for path in _leaves(data)},
                   key=lambda c: (c[0], [str(p) for p in c[1]]))
NAN, INF = float("nan"), float("inf")
SCENARIO_HOSTILE = [NAN, INF, -INF, 0, 0.0, -1, -1e-300, 1e308, -1e308, 10**30, 10**400, -(10**400), True,
                    "", "abc", "x" * 10000,
                    "\u0663", [], [NAN] * 6, [INF] * 3, [1e308] * 6, [-1e308] * 2, {}, {"a": 1}]


def _check_refusal(exc: ConfigError, path):
    """One short line that names the key, or at least its section (cross-key checks name the pair)."""
    msg = str(exc)
    assert "\n" not in msg and len(msg) < 600, msg
    assert str(path[-1]) in msg or str(path[0]) in msg, (path, msg)


@pytest.mark.slow
def test_every_scenario_key_refuses_hostile_values_or_designs_cleanly():
    """Each value either parses into finite numbers that the design accepts or refuses with a ConfigError, or
    is refused by parse_scenario with one line naming the key; never any other exception."""
    from offboard.control.design import TubeDesign

    designed, seen = 0, set()
    for name, path in KEY_CASES:
        for value in SCENARIO_HOSTILE:
            data = _set(SCENARIOS[name], path, value)
            try:
                sc = parse_scenario(data, name)
            except ConfigError as exc:
                _check_refusal(exc, path)
                continue
            for arr in (sc.Q, sc.P, sc.x_lower, sc.x_upper, sc.u_lower, sc.u_upper, sc.x0, sc.reference):
                assert all(math.isfinite(float(v)) for v in arr.ravel()), (path, value)
            assert math.isfinite(sc.dt) and math.isfinite(sc.terminal_tol) and math.isfinite(sc.tube_eps)
            # design what could change the design, once per value (0 and 0.0 are one case), on the paper's
            # scenario only (the coupled 6-D model takes seconds a design: the others are only parsed here)
            case = (name, path, repr(float(value)) if isinstance(value, (int, float)) else repr(value))
            if path == ("name",) or name != "paper.toml" or case in seen:
                continue
            seen.add(case)
            try:
                TubeDesign(sc)
                designed += 1
            except ConfigError as exc:
                assert "\n" not in str(exc), str(exc)
    assert designed > 0


@settings(max_examples=EXAMPLES, deadline=None)
@given(case=st.sampled_from(KEY_CASES), value=st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(), st.integers(min_value=10**300),
    st.text(max_size=20), st.booleans(), st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=7)))
def test_random_scenario_values_parse_finite_or_are_refused(case, value):
    name, path = case
    try:
        sc = parse_scenario(_set(SCENARIOS[name], path, value), name)
    except ConfigError as exc:
        _check_refusal(exc, path)
        return
    for arr in (sc.Q, sc.P, sc.x_lower, sc.x_upper, sc.u_lower, sc.u_upper, sc.x0, sc.reference):
        assert all(math.isfinite(float(v)) and abs(float(v)) <= 1e6 for v in arr.ravel()), (path, value)


# the keys a scenario section may hold (the scenario format's documentation is paper.toml)
VALID = {
    "": {"name", "dt", "horizon", "model", "weights", "constraints", "feedback", "tube", "terminal", "initial",
         "disturbance"},
    "weights": {"Q", "P"}, "constraints": {"x_lower", "x_upper", "u_lower", "u_upper", "halfspace"},
    "feedback": {"k_poles", "kf_poles", "k", "kf"}, "tube": {"method", "iterations", "eps"},
    "terminal": {"rule", "tol", "max_iter"}, "initial": {"x0", "reference"},
    "disturbance": {"wall_axis", "wall_position_m", "wall_normal", "wall_point_m", "wall_accel_max_mps2",
                    "wall_decay_m", "random_accel_max_mps2", "random_hold_s", "tracking_accel_max_mps2",
                    "arc_facets", "w_lower", "w_upper"},
}


@settings(max_examples=100, deadline=None)
@given(section=st.sampled_from(sorted(VALID)), key=st.text(min_size=1, max_size=60))
def test_random_unknown_keys_are_refused_naming_the_key(section, key):
    data = copy.deepcopy(SCENARIOS["paper.toml"])
    t = data if not section else data[section]
    if key in VALID[section]:
        return
    t[key] = 1
    with pytest.raises(ConfigError) as e:
        parse_scenario(data, "s.toml")
    msg = str(e.value)
    assert "\n" not in msg and "unknown key" in msg and "did you mean" in msg, msg


@pytest.mark.parametrize("section, key, nearest", [
    ("", "refrence", "reference"), ("tube", "iteratons", "iterations"), ("weights", "R", "P"),
    ("terminal", "max_itr", "max_iter"), ("initial", "x_0", "x0"), ("disturbance", "wall_acel_max_mps2",
                                                                     "wall_accel_max_mps2"),
    ("feedback", "k_pole", "k_poles"), ("constraints", "u_uper", "u_upper"), ("", "horizn", "horizon"),
])
def test_unknown_key_names_the_nearest_valid_one(section, key, nearest):
    data = copy.deepcopy(SCENARIOS["paper.toml"])
    (data if not section else data[section])[key] = 1
    with pytest.raises(ConfigError) as e:
        parse_scenario(data, "s.toml")
    msg = str(e.value)
    assert key in msg and f"'{nearest}'" in msg and "\n" not in msg, msg


@pytest.mark.parametrize("feedback, words", [
    ({"k": "LQR"}, ["[feedback] k", "lqr"]), ({"kf": 0.9}, ["[feedback] kf", "lqr"]),
    ({"k": "lqr", "k_poles": [0.7, 0.6]}, ["[feedback] k", "not both"]),
])
def test_feedback_gain_choice_is_strict(feedback, words):
    data = copy.deepcopy(SCENARIOS["paper.toml"])
    data["feedback"].update(feedback)
    with pytest.raises(ConfigError) as e:
        parse_scenario(data, "s.toml")
    for w in words:
        assert w in str(e.value), str(e.value)


def test_unknown_halfspace_key_is_refused():
    data = copy.deepcopy(SCENARIOS["slanted_wall.toml"])
    data["constraints"]["halfspace"][0]["c"] = 1.0
    with pytest.raises(ConfigError, match=r"halfspace\[0\]\.c: unknown key; did you mean"):
        parse_scenario(data, "s.toml")


def test_a_scenario_that_is_not_utf8_is_one_line(tmp_path):
    text = (ROOT / "offboard" / "scenarios" / "paper.toml").read_bytes()
    p = tmp_path / "latin1.toml"
    p.write_bytes(b'# caf\xe9 (Latin-1)\n' + text)
    with pytest.raises(ConfigError, match="UTF-8") as e:
        load_scenario(p)
    assert "\n" not in str(e.value)
    code = offboard_main(["design", "--scenario", str(p)])
    assert code == 2


BAD_SCENARIOS = {  # name -> (bytes of the file, words of the one line)
    "typo_iterations": (lambda t: t.replace(b"iterations = 6", b"iteratons = 6", 1), ["iteratons", "'iterations'"]),
    "weights_R": (lambda t: t.replace(b"[weights]", b"[weights]\nR = 0.1", 1), ["[weights] R", "'P'"]),
    "top_refrence": (lambda t: b"refrence = [0.0, 0.0, 0.0]\n" + t, ["refrence", "'reference'"]),
    "latin1": (lambda t: b"# caf\xe9\n" + t, ["UTF-8"]),
    "max_iter_1": (lambda t: t.replace(b"max_iter = 200", b"max_iter = 1", 1), ["[terminal]", "invariant"]),
    "dt_nan": (lambda t: t.replace(b"dt = 0.1 ", b"dt = nan ", 1), ["dt", "finite"]),
    "wall_accel_inf": (lambda t: t.replace(b"wall_accel_max_mps2 = ", b"wall_accel_max_mps2 = inf #", 1),
                       ["wall_accel_max_mps2"]),
}


@pytest.mark.timeout(90)
@pytest.mark.parametrize("command", ["fly", "demo"])
@pytest.mark.parametrize("bad", sorted(BAD_SCENARIOS))
def test_fly_and_demo_refuse_bad_scenarios_before_connecting(command, bad, tmp_path, capsys):
    paper = (ROOT / "offboard" / "scenarios" / "paper.toml").read_bytes()
    mutate, words = BAD_SCENARIOS[bad]
    text = mutate(paper)
    assert text != paper
    p = tmp_path / f"{bad}.toml"
    p.write_bytes(text)
    extra = (["--connect", f"udpin:127.0.0.1:{_free_udp_port()}", "--tlog", str(tmp_path / "f.tlog"), "--steps",
              str(tmp_path / "s.csv")] if command == "fly" else ["--out", str(tmp_path / "out"), "--no-plots"])
    code = offboard_main([command, "--scenario", str(p), *extra])
    assert_one_line_exit_2(code, capsys.readouterr().err, *words)


# ---------------------------------------------------------------------------------- end to end, subprocesses
def _env():
    return {**os.environ, "MAVLINK20": "1",
            "PYTHONPATH": os.pathsep.join([str(CODE), os.environ.get("PYTHONPATH", "")])}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scenario_file(tmp_path, name, old, new):
    text = (ROOT / "offboard" / "scenarios" / "paper.toml").read_text()
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new, 1))
    return p


async def _run(argv, cwd, timeout_s=60.0):
    """(exit code or None if it had to be killed, stderr) of a subprocess running the code under test."""
    p = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.DEVNULL,
                                             stderr=asyncio.subprocess.PIPE, cwd=cwd, env=_env())
    try:
        _, err = await asyncio.wait_for(p.communicate(), timeout_s)
    except TimeoutError:
        p.kill()
        _, err = await p.communicate()
        return None, err.decode(errors="replace")
    return p.returncode, err.decode(errors="replace")


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_end_to_end_one_line_exit_2_and_the_real_vehicle_never_arms(tmp_path):
    """The real command lines as subprocesses. `offboard fly` runs against the real simulator process (loopback,
    --startup instant) with the inputs that used to arm it, hang or crash; the vehicle's GCS heartbeats (its GCS
    link, decoded by pymavlink) must never show it armed. Meanwhile `demo`, `python -m sim` and `offboard sim`
    refuse theirs, the demo before it starts a simulator."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    max_iter_1 = _scenario_file(tmp_path, "max_iter_1.toml", "max_iter = 200", "max_iter = 1")
    fly_cases = [
        (["--stale-timeout", "nan"], ["--stale-timeout", "s"]),
        (["--stale-timeout", "0"], ["--stale-timeout"]),
        (["--altitude=-5"], ["--altitude", "m"]),
        (["--scenario", str(max_iter_1)], ["[terminal]", "invariant"]),
    ]
    others = {
        "demo": ([sys.executable, "-m", "offboard", "demo", "--scenario", str(max_iter_1), "--out",
                  str(tmp_path / "d"), "--no-plots"], ["[terminal]", "invariant"]),
        "demo_nan": ([sys.executable, "-m", "offboard", "demo", "--duration", "nan", "--out", str(tmp_path / "d2")],
                     ["--duration"]),
        "sim": ([sys.executable, "-m", "sim", "--lockstep-period", "1e308"], ["--lockstep-period", "s"]),
        "offboard_sim": ([sys.executable, "-m", "offboard", "sim", "--random-hold", "nan"], ["--random-hold"]),
    }
    agent_port, gcs_remote = _free_udp_port(), _free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", gcs_remote))
    gcs.setblocking(False)
    heartbeats = []
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True

    def drain():
        while True:
            try:
                data = gcs.recv(65536)
            except BlockingIOError:
                return
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    heartbeats.append(m.base_mode)

    async def flights():
        out = []
        for i, (extra, _) in enumerate(fly_cases):  # one at a time: they all listen on the agent port
            out.append(await _run([sys.executable, "-m", "offboard", "fly", "--connect",
                                   f"udpin:127.0.0.1:{agent_port}",
                                   "--quiet", "--tlog", str(tmp_path / f"f{i}.tlog"), "--steps",
                                   str(tmp_path / f"s{i}.csv"), *extra], tmp_path, 40.0))
            drain()
        return out

    async def go():
        sim = SimProcess(agent_port=agent_port, gcs_remote_port=gcs_remote, lockstep=False, seed=None,
                         start_ned=None, startup="instant", extra=["--tcp", "off"], cwd=ROOT)
        await sim.start(timeout_s=60)
        try:
            results = await asyncio.gather(flights(), *(_run(argv, tmp_path) for argv, _ in others.values()))
            await asyncio.sleep(1.2)  # one more heartbeat after the last run
            drain()
            return results
        finally:
            await sim.stop(sig=signal.SIGTERM)

    try:
        fly_results, *other_results = asyncio.run(go())
    finally:
        gcs.close()
    for (extra, words), (code, err) in zip(fly_cases, fly_results, strict=True):
        assert code is not None, f"fly {extra} was still running after 40 s"
        assert_one_line_exit_2(code, err, *words)
    for i in range(len(fly_cases)):  # nothing was received: fly never connected
        tlog = tmp_path / f"f{i}.tlog"
        assert not tlog.exists() or tlog.stat().st_size == 0
    assert heartbeats, "no heartbeat from the simulator's GCS link"
    assert not any(b & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for b in heartbeats), "the vehicle was armed"
    for (name, (_argv, words)), (code, err) in zip(others.items(), other_results, strict=True):
        assert code is not None, f"{name} was still running after 60 s"
        assert_one_line_exit_2(code, err, *words)
    tlog = tmp_path / "d" / "flight.tlog"  # no simulator was started by the demo, nothing flown
    assert not tlog.exists() or tlog.stat().st_size == 0
