"""The fast controller step (reused active sets, one product for all blocks, cached prediction maps) against
independent solves: every block's QP solved by another backend (Clarabel through qpsolvers) at the state the
controller solved for, the whole controller on that backend, daqp without the reused active sets, and the former
step path (the frozen copy kept by benchmarks/bench_honest_step.py), on closed loops of the double integrator,
the first-order lag and the lag with delays, both controllers."""

from __future__ import annotations

import importlib.util
import sys
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import qpsolvers
import scipy.linalg
import scipy.sparse as sp

from offboard.control.closed_loop import DisturbanceModel
from offboard.control.design import TubeDesign
from offboard.control.model import axis_model
from offboard.control.mpc import ModifiedTubeMPC, StepStatus, TubeMPC
from offboard.control.qp import SOLVERS, make_solver
from offboard.control.qp import StepStatus as QPStatus
from offboard.control.scenario import parse_scenario

BASELINE = Path(__file__).resolve().parents[1] / "benchmarks" / "baseline_step.py"
# the fast tier runs the model with everything (lag, delay, estimation error); the others are slow
MODELS = [pytest.param("double integrator", marks=pytest.mark.slow), pytest.param("lag", marks=pytest.mark.slow),
          "lag and delay"]


def _design(**sections) -> TubeDesign:
    d = tomllib.loads(resources.files("offboard").joinpath("scenarios", "paper.toml").read_text())
    d.update(sections)
    return TubeDesign(parse_scenario(d, "test.toml"))


@pytest.fixture(scope="module")
def designs() -> dict[str, TubeDesign]:
    lag = {"kind": "first_order_lag", "tau_s": [0.03, 0.03, 0.02]}
    return {
        "double integrator": _design(),
        "lag": _design(model=lag, tube={"method": "template"}),
        "lag and delay": _design(model={**lag, "delay_s": [0.05, 0.05, 0.0]}, tube={"method": "template"},
                                 estimation={"e_lower": [-0.003, -0.03], "e_upper": [0.003, 0.03]}),
    }


def _plant(design: TubeDesign):
    As, Bs = zip(*[axis_model(design.dt, design.scenario.axis_model, float(t)) for t in design.scenario.tau_s],
                 strict=True)
    return scipy.linalg.block_diag(*As), scipy.linalg.block_diag(*Bs)


def _controller(cls, design: TubeDesign, **kw):
    return cls(design, design.scenario.x0, **kw) if cls is TubeMPC else cls(design, **kw)


def _clarabel(qp, p: np.ndarray) -> np.ndarray | None:
    """The block's QP at parameter p by Clarabel (an interior-point method: nothing shared with daqp)."""
    prob = qpsolvers.Problem(sp.csc_matrix(qp.H), qp.G @ p, sp.csc_matrix(qp.C), qp.d + qp.E @ p)
    sol = qpsolvers.solve_problem(prob, solver="clarabel", tol_feas=1e-10, tol_gap_abs=1e-10, tol_gap_rel=1e-10)
    return sol.x if sol.found else None


def _run(ctrl, design, seed: int, steps: int, states: np.ndarray | None = None, age: float = 0.0):
    """Closed loop (the design's own plant, scenario disturbance); `states` (steps, 6), when given, replaces the
    plant's state (random states); yields (step result, the full state the controller solved for)."""
    A, B = _plant(design)
    x = design.full_state(design.scenario.x0)
    dm = DisturbanceModel(design, seed=seed)
    for k in range(steps):
        x6 = design.pv_part(x) if states is None else states[k]
        r = ctrl.step(x6, t_s=k * design.dt, age_s=age)
        yield r, ctrl._prev[0].copy()
        x = A @ x + B @ r.u + design.full_state(dm.sample(x6))


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("cls", [TubeMPC, ModifiedTubeMPC])
def test_each_block_solution_matches_clarabel_on_the_same_qp(designs, name, cls):
    design = designs[name]
    ctrl = _controller(cls, design)
    n = 0
    for r, xf in _run(ctrl, design, seed=3, steps=40):
        assert r.status == StepStatus.OPTIMAL
        for b in ctrl.blocks:
            p = xf[b.sx] if cls is ModifiedTubeMPC else r.x_bar_full[b.sx]
            z = _clarabel(b.qp, p)
            assert z is not None
            xb0, ub = b.qp.split(z, p)
            assert np.allclose(r.x_bar_full[b.sx], xb0, atol=1e-6), (name, b.a.name)
            assert np.allclose(r.u_bar_traj[:, b.su], ub, atol=1e-6), (name, b.a.name)
        e = xf - r.x_bar_full
        u = np.clip(r.u_bar + ctrl.K @ e, design.scenario.u_lower, design.scenario.u_upper)
        assert np.allclose(r.u, u, atol=1e-12)
        n += 1
    assert n == 40
    assert sum(b.solver.reused for b in ctrl.blocks) > 0  # the fast path was exercised


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", ["double integrator", "lag and delay"])
def test_modified_from_random_states_matches_clarabel(designs, name):
    """Random states in X_N, one after the other (every step a new active set is possible)."""
    design = designs[name]
    rng = np.random.default_rng(11)
    states = []
    while len(states) < 60:
        x = rng.uniform(design.scenario.x_lower, design.scenario.x_upper) * rng.uniform(0.05, 0.8)
        if design.contains_initial_state(x):
            states.append(x)
        if len(states) % 3 == 0 and states:  # and small moves, where the last active set usually holds
            x2 = states[-1] + rng.normal(0, 1e-3, 6)
            if design.contains_initial_state(x2):
                states.append(x2)
    states = np.array(states[:60])
    ctrl = ModifiedTubeMPC(design)
    optimal = 0
    for r, xf in _run(ctrl, design, seed=0, steps=60, states=states):
        # (with the delay the state solved for is the measurement predicted forward: it may leave X_N)
        zs = [_clarabel(b.qp, xf[b.sx]) for b in ctrl.blocks]
        if any(z is None for z in zs):
            assert r.status != StepStatus.OPTIMAL
            continue
        assert r.status == StepStatus.OPTIMAL
        optimal += 1
        for b, z in zip(ctrl.blocks, zs, strict=True):
            xb0, ub = b.qp.split(z, xf[b.sx])
            assert np.allclose(r.x_bar_full[b.sx], xb0, atol=1e-6)
            assert np.allclose(r.u_bar_traj[:, b.su], ub, atol=1e-6)
    assert optimal >= 40


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", ["double integrator", "lag", "lag and delay"])
@pytest.mark.parametrize("cls", [TubeMPC, ModifiedTubeMPC])
def test_fast_step_equals_daqp_without_reuse_and_the_clarabel_controller(designs, name, cls):
    """Same closed loop three ways: the fast step, daqp solving every block at every step (no reused active
    set, no batch), and the controller on the Clarabel backend."""
    design = designs[name]
    fast, plain = _controller(cls, design), _controller(cls, design)
    plain._reused = lambda x: None  # type: ignore[method-assign]
    clar = _controller(cls, design, solver="clarabel")
    A, B = _plant(design)
    x = design.full_state(design.scenario.x0)
    dm = DisturbanceModel(design, seed=5)
    for k in range(40):
        x6 = design.pv_part(x)
        for b in plain.blocks:
            b.solver.active_map = None
        rf = fast.step(x6, t_s=k * design.dt, age_s=0.01)
        rp = plain.step(x6, t_s=k * design.dt, age_s=0.01)
        rc = clar.step(x6, t_s=k * design.dt, age_s=0.01)
        assert rf.status == rp.status == rc.status == "optimal"
        for f in ("u", "u_bar", "x_bar", "x_bar_traj", "u_bar_traj", "residual"):
            a, b_ = getattr(rf, f), getattr(rp, f)
            assert (a is None) == (b_ is None), f
            if a is not None:
                assert np.allclose(a, b_, atol=1e-9, rtol=0), (k, f)
                assert np.allclose(a, getattr(rc, f), atol=1e-4), (k, f)  # (Clarabel at eps 1e-9: looser)
        assert rf.tube_distance == pytest.approx(rp.tube_distance, abs=1e-9)
        assert rf.z_gauge == pytest.approx(rp.z_gauge, abs=1e-9)
        assert rf.residual_in_W == rp.residual_in_W
        x = A @ x + B @ rf.u + design.full_state(dm.sample(x6))
    assert sum(b.solver.reused for b in fast.blocks) > 0 and sum(b.solver.reused for b in plain.blocks) == 0


def _baseline():
    if not BASELINE.exists():
        pytest.skip("benchmarks/baseline_step.py is not in this tree")
    if "baseline_step" in sys.modules:
        return sys.modules["baseline_step"]
    spec = importlib.util.spec_from_file_location("baseline_step", BASELINE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["baseline_step"] = mod  # (its dataclasses look their module up)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("kind", ["tube", "modified"])
def test_same_steps_as_the_former_step_path(designs, name, kind):
    """u, x̄, status, residuals and tube figures equal the former implementation's to 1e-9 on closed loops,
    with irregular periods, measurement ages, a non-finite state and an infeasible state in the sequence. (The
    two changes of behaviour since are asked of the former path too: TubeMPC anchoring x̄ again after an
    irregular period, by its own anchor; the residual over one dt of the model from the last base time, not
    over the base times' own spacing, by its own evolution.)"""
    old = _baseline()
    design = designs[name]
    new_c = TubeMPC(design, design.scenario.x0) if kind == "tube" else ModifiedTubeMPC(design)
    old_c = old.TubeMPC(design, design.scenario.x0) if kind == "tube" else old.ModifiedTubeMPC(design)
    evolve = old_c._evolve  # (used for the residual only)
    old_c._evolve = lambda xp, tp, t1: evolve(xp, tp, tp + design.dt)
    A, B = _plant(design)
    x = design.full_state(design.scenario.x0)
    dm = DisturbanceModel(design, seed=9)
    rng = np.random.default_rng(2)
    t = 0.0
    prev_base = None  # the last finite step's base time (measurement time + age)
    for k in range(50):
        x6 = design.pv_part(x)
        if k == 20:
            x6 = x6.copy()
            x6[2] = np.nan
        if k == 30:
            x6 = np.array([0.0, 0.0, 0.95, 0.99, 0.0, 0.0])  # outside X_N: infeasible (fallback)
        age = float(rng.choice([0.0, 0.0, 0.013, 0.04]))
        t += design.dt * float(rng.choice([1.0, 1.0, 1.0, 0.5, 2.0]))
        finite = bool(np.all(np.isfinite(x6)))
        if kind == "tube" and finite and prev_base is not None and abs(t + age - prev_base - design.dt) > \
                0.25 * design.dt:
            old_c._anchor_pending = True  # the one change since: TubeMPC anchors x̄ again after an irregular period
        if finite:
            prev_base = t + age
        rn, ro = new_c.step(x6, t_s=t, age_s=age), old_c.step(x6, t_s=t, age_s=age)
        assert rn.status == ro.status, k
        assert isinstance(rn.status, StepStatus) and rn.status == str(ro.status)
        assert rn.fallback == ro.fallback
        for f in ("u", "u_bar", "x_bar", "x_bar_traj", "u_bar_traj", "x_bar_full", "residual"):
            a, b_ = getattr(rn, f), getattr(ro, f)
            assert (a is None) == (b_ is None), (k, f)
            if a is not None:
                assert np.allclose(a, b_, atol=1e-9, rtol=0), (k, f, np.abs(a - b_).max())
        for f in ("tube_distance", "z_gauge"):
            a, b_ = getattr(rn, f), getattr(ro, f)
            assert a == b_ or abs(a - b_) <= 1e-9, (k, f)
        assert rn.in_tube == ro.in_tube and rn.residual_in_W == ro.residual_in_W, k
        if np.all(np.isfinite(x6)) and k != 30:
            x = A @ x + B @ rn.u + design.full_state(dm.sample(x6))


def test_step_status_is_a_str_enum_with_the_former_values():
    assert [s.value for s in StepStatus] == ["optimal", "infeasible", "failed", "fallback"]
    assert StepStatus.OPTIMAL == "optimal" and f"{StepStatus.INFEASIBLE}" == "infeasible"
    assert StepStatus is QPStatus


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_backend_behind_the_one_interface(designs, solver):
    """make_solver builds each backend on the same QP; all agree with daqp at a state inside X_N."""
    design = designs["double integrator"]
    ctrl = ModifiedTubeMPC(design)
    b = ctrl.blocks[0]
    p = np.array([0.3, 0.2])
    ref = make_solver(b.qp, "daqp").solve(p)
    try:
        sol = make_solver(b.qp, solver).solve(p)
    except ImportError:
        pytest.skip(f"{solver} is not installed")
    if solver in ("scs", "cvxopt") and sol.status != QPStatus.OPTIMAL:
        pytest.skip(f"{solver} did not reach the tolerance here")
    assert sol.status == QPStatus.OPTIMAL and ref.z is not None and sol.z is not None
    assert np.allclose(sol.z, ref.z, atol=1e-4)
    with pytest.raises(ValueError, match="solver must be one of"):
        make_solver(b.qp, "nope")


@pytest.mark.parametrize("cls", [TubeMPC, ModifiedTubeMPC], ids=["TubeMPC", "ModifiedTubeMPC"])
@pytest.mark.parametrize("timing", ["regular", "age changes", "late periods", "reference change"])
def test_regular_steps_reuse_the_prediction_pattern_it_would_compute(designs, cls, timing):
    """After enough regular periods the prediction's map key is the last step's without computing it: at every
    step it equals the key computed from the command schedule (periods late by 30 %, ages that change, a
    reference change, which drops the residual of its period)."""
    from offboard.control.prediction import DelayPrediction

    d = designs["lag and delay"]
    A, B = _plant(d)
    ctrl = _controller(cls, d)
    dm = DisturbanceModel(d, seed=3)
    x, t, reused = d.full_state(d.scenario.x0), 0.0, 0
    for k in range(120):
        t += d.dt * (1.3 if timing == "late periods" and k % 17 == 5 else 1.0)
        age = 0.0 if timing == "regular" else (0.02 if k % 40 < 30 else 0.035) if timing == "age changes" else 0.01
        prev, t0 = ctrl._prev, ctrl._t_last
        will_reuse = ctrl._key is not None and t0 is not None and abs(t - t0 - d.dt) <= 1e-12 and \
            age == ctrl._age and ctrl._regular + 1 >= ctrl._regular_need
        lag = ctrl._lag and t0 is not None and t > t0 + 1e-12
        res = prev is not None and abs(t + age - prev[1] - d.dt) <= 0.25 * d.dt
        want = DelayPrediction._pattern(ctrl, t, t0, age, lag, age > 0 or ctrl._any_delay, res, prev)
        if timing == "reference change" and k == 60:
            ctrl.set_reference(np.array([0.0, 0.3, 0.2]))
            prev, res = None, False
            want = DelayPrediction._pattern(ctrl, t, t0, age, lag, age > 0 or ctrl._any_delay, res, prev)
        x6 = d.pv_part(x)
        r = ctrl.step(x6, t_s=t, age_s=age)
        assert ctrl._key == want, (k, ctrl._key, want)
        reused += will_reuse
        x = A @ x + B @ r.u + d.full_state(dm.sample(x6))
    assert reused > 60, reused  # the fast path is taken
