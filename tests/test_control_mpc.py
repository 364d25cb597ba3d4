"""Tube MPC controllers on the linear model: Propositions 1 and 3, recursive feasibility, QP vs cvxpy, fallback."""

from dataclasses import replace

import numpy as np
import pytest

from offboard import ModifiedTubeMPC, TubeDesign, TubeMPC
from offboard.control.closed_loop import simulate
from offboard.control.model import coupled_model
from offboard.control.scenario import load_scenario
from offboard.errors import ConfigError


@pytest.fixture(scope="module")
def design():
    return TubeDesign.from_scenario()


def _check_run(design, out):
    sc = design.scenario
    x, u = out["x"], out["u"]
    assert np.all(x >= sc.x_lower - 1e-9) and np.all(x <= sc.x_upper + 1e-9), "x left X"
    assert np.all(u >= sc.u_lower - 1e-12) and np.all(u <= sc.u_upper + 1e-12), "u left U"
    assert np.all(np.isfinite(u))
    assert list(out["status"]) == ["optimal"] * len(u), "recursive feasibility lost"
    for a in design.axes:  # Proposition 1, checked with the sets library (independent of tube_distance)
        idx = list(a.state_index)
        z = x[:-1, idx] - out["x_bar"][:, idx]
        assert np.all(a.Z.contains(z, tol=1e-9)), f"x - x̄ left Z on axis {a.name}"
    assert np.all(out["in_tube"]) and np.all(out["tube_distance"] <= 1e-7)


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["tube", "modified"])
@pytest.mark.parametrize("disturbance", ["model", "extreme"])
def test_closed_loop_many_disturbance_sequences(design, kind, disturbance):
    for seed in range(12):
        out = simulate(design, kind, steps=50, seed=seed, disturbance=disturbance)
        _check_run(design, out)
    # it regulates: after 50 steps the state is in a small neighbourhood of the origin (Z-sized)
    assert np.all(np.abs(out["x"][-1][[0, 2, 4]]) < 0.1)


@pytest.mark.timeout(120)
def test_modified_from_random_states_in_X_N(design):
    rng = np.random.default_rng(7)
    for seed in range(10):
        x0 = np.zeros(6)
        for a in design.axes:  # a random convex combination of X_N's vertices
            V = a.X_N_full.vertices
            lam = rng.dirichlet(np.ones(len(V)) * 0.3)
            x0[list(a.state_index)] = 0.999 * (lam @ V)
        assert design.contains_initial_state(x0)
        out = simulate(design, "modified", x0=x0, steps=40, seed=seed, disturbance="extreme")
        _check_run(design, out)


def test_tube_nominal_follows_eq7(design):
    out = simulate(design, "tube", steps=30, seed=3)
    A, B = coupled_model(design.dt)
    xb, ub = out["x_bar"], out["u_bar"]
    assert np.allclose(xb[1:], xb[:-1] @ A.T + ub[:-1] @ B.T, atol=1e-9)
    assert np.allclose(xb[0], design.scenario.x0)


def test_proposition_3(design):
    """x in Z gives x̄_0 = 0, ū = 0 and u = K x."""
    ctrl = ModifiedTubeMPC(design)
    rng = np.random.default_rng(1)
    for _ in range(30):
        x = np.zeros(6)
        for a in design.axes:
            V = a.Z.vertices
            x[list(a.state_index)] = 0.98 * (rng.dirichlet(np.ones(len(V)) * 0.2) @ V)
        r = ctrl.step(x)
        assert r.status == "optimal"
        assert np.allclose(r.x_bar, 0, atol=1e-7) and np.allclose(r.u_bar_traj, 0, atol=1e-7)
        assert np.allclose(r.u, design.K @ x, atol=1e-6)


def _cvxpy_solve(a, N, x, modified):
    """P_N / P̌_N written directly from the paper (states kept as variables), solved by Clarabel."""
    import cvxpy as cp

    n, m = a.B.shape
    xb = cp.Variable((N + 1, n))
    ub = cp.Variable((N, m))
    cons = []
    for i in range(N):
        cons += [xb[i + 1] == a.A @ xb[i] + a.B @ ub[i], a.U_bar.A @ ub[i] <= a.U_bar.b]
        if modified or i > 0:
            cons += [a.X_bar.A @ xb[i] <= a.X_bar.b]
    cons += [a.X_f.A @ xb[N] <= a.X_f.b]
    cons += [a.Z.A @ (x - xb[0]) <= a.Z.b] if modified else [xb[0] == x]
    cost = sum(cp.quad_form(xb[i], a.Q) + cp.quad_form(ub[i], a.P) for i in range(N)) + cp.quad_form(xb[N], a.Q_f)
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert prob.status == "optimal"
    return xb.value[0], ub.value


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["tube", "modified"])
def test_each_qp_solution_matches_cvxpy_clarabel(design, kind):
    out = simulate(design, kind, steps=25, seed=11)
    ctrl = TubeMPC(design, design.scenario.x0) if kind == "tube" else ModifiedTubeMPC(design)
    for k in range(0, 25, 3):
        x = out["x"][k]
        if kind == "tube":
            ctrl.x_nominal = out["x_bar"][k].copy()
        r = ctrl.step(x)
        assert r.status == "optimal"
        for a in design.axes:
            idx, iu = list(a.state_index), list(a.input_index)
            p = x[idx] if kind == "modified" else out["x_bar"][k][idx]
            xb0, ub = _cvxpy_solve(a, design.N, p, kind == "modified")
            assert np.allclose(r.x_bar[idx], xb0, atol=1e-6), (k, a.name)
            assert np.allclose(r.u_bar_traj[:, iu], ub, atol=1e-6), (k, a.name)


@pytest.mark.parametrize("solver", ["proxsuite", "clarabel", "osqp"])
def test_other_solvers_selectable_and_agree(design, solver):
    x = np.array([0.3, 0.2, 0.4, -0.3, 0.2, 0.1])
    ref = ModifiedTubeMPC(design).step(x)
    r = ModifiedTubeMPC(design, solver=solver).step(x)
    assert r.status == "optimal"
    assert np.allclose(r.u, ref.u, atol=1e-4 if solver == "osqp" else 1e-6)


def test_infeasible_state_falls_back_inside_U(design):
    ctrl = ModifiedTubeMPC(design)
    x = np.array([0.0, 0.0, 0.95, 0.99, 0.0, 0.0])  # fast toward the upper p_y bound: outside X_N
    assert not design.contains_initial_state(x)
    r = ctrl.step(x)
    assert r.status == "infeasible" and "y" in r.fallback
    assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.0)
    assert r.u[2] == pytest.approx(0.0)  # x and z axes are fine and solved: z at rest at 0 -> ū = 0
    r2 = ctrl.step(np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0]))
    assert r2.status == "fallback" and np.all(np.isfinite(r2.u)) and np.all(np.abs(r2.u) <= 1.0)
    r3 = ctrl.step(np.zeros(6))  # recovers
    assert r3.status == "optimal" and np.allclose(r3.u, 0, atol=1e-7)


def test_fallback_is_the_shifted_plan(design):
    ctrl = ModifiedTubeMPC(design)
    x = design.scenario.x0.copy()
    r1 = ctrl.step(x)
    x_bad = np.array([0.0, 0.0, 0.95, 0.99, 0.0, 0.0])
    r2 = ctrl.step(x_bad)
    # y block uses x̄_1 of the previous plan, ū_1 of the previous plan
    assert np.allclose(r2.x_bar[2:4], r1.x_bar_traj[1, 2:4])
    assert np.allclose(r2.u_bar[1], r1.u_bar_traj[1, 1])


def test_reference_change_and_check(design):
    with pytest.raises(ConfigError, match="reference"):
        design.check_reference([0.0, -0.499, 0.0])  # inside X but the tube does not fit
    with pytest.raises(ConfigError, match="p_y"):
        design.with_reference([0.0, 2.0, 0.0])
    d2 = design.with_reference([1.0, 0.3, 0.4])
    assert np.allclose(d2.axes[0].X.support(np.array([[1.0, 0], [-1.0, 0]])), [4.0, 6.0])  # p_x - 1 in [-6, 4]
    ctrl = ModifiedTubeMPC(design)
    ctrl.set_reference([1.0, 0.3, 0.4])
    r = ctrl.step(np.array([-0.3, 0.0, 0.2, 0.0, -0.2, 0.0]))
    assert r.status == "optimal"
    with pytest.raises(ConfigError):
        ctrl.set_reference([0.0, 0.0, 5.0])


@pytest.mark.slow
def test_coupled_model_agrees_with_per_axis_on_box_scenario(design):
    sc = load_scenario()
    coupled = TubeDesign(replace(sc, model="coupled"))
    assert coupled.coupled and len(coupled.axes) == 1 and coupled.axes[0].A.shape == (6, 6)
    rng = np.random.default_rng(5)
    for cls in (ModifiedTubeMPC,):
        a, b = cls(coupled), cls(design)
        n = 0
        while n < 6:
            x = sc.x0 * rng.uniform(-1, 1, 6)
            if not design.contains_initial_state(x):
                continue
            n += 1
            ra, rb = a.step(x), b.step(x)
            assert ra.status == rb.status == "optimal"
            assert np.allclose(ra.u, rb.u, atol=1e-7) and np.allclose(ra.x_bar, rb.x_bar, atol=1e-7)
    ta, tb = TubeMPC(coupled, sc.x0), TubeMPC(design, sc.x0)
    for _ in range(5):
        ra, rb = ta.step(sc.x0), tb.step(sc.x0)
        assert np.allclose(ra.u, rb.u, atol=1e-7)
    x = np.array([0.2, 0.1, 0.9, 0.9, 0.1, 0.0])
    assert coupled.contains_initial_state(x) == design.contains_initial_state(x)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_coupled_slanted_wall_scenario():
    from importlib import resources

    path = resources.files("offboard").joinpath("scenarios", "slanted_wall.toml")
    d = TubeDesign.from_scenario(str(path))
    assert d.coupled and d.axes[0].name == "coupled"
    a = d.scenario.halfspaces_A[0]
    b = d.scenario.halfspaces_b[0]
    for kind in ("tube", "modified"):
        for seed in range(3):
            out = simulate(d, kind, steps=40, seed=seed, disturbance="model")
            assert list(out["status"]) == ["optimal"] * 40
            assert np.all(out["x"] @ a <= b + 1e-9)  # the slanted half-space holds
            assert np.all(out["in_tube"])
            assert np.all(np.abs(out["u"]) <= 1 + 1e-12)


@pytest.mark.parametrize("cls", [TubeMPC, ModifiedTubeMPC])
def test_reused_active_sets_step_equals_a_solve_of_every_block(design, cls):
    """The step from the blocks' reused active sets (one product for all axes) gives the same steps as daqp
    solving every block's QP at every step."""
    args = (design, design.scenario.x0) if cls is TubeMPC else (design,)
    fast, slow = cls(*args), cls(*args)
    slow._reused = lambda x: None
    A, B = coupled_model(design.dt)
    from offboard.control.closed_loop import DisturbanceModel

    dm = DisturbanceModel(design, seed=4, kind="extreme")
    x = design.scenario.x0.copy()
    for _ in range(30):
        for b in slow.blocks:
            b.solver.active_map = None
        rf, rs = fast.step(x), slow.step(x)
        assert rf.status == rs.status == "optimal"
        for f in ("u", "u_bar", "x_bar", "x_bar_traj", "u_bar_traj"):
            assert np.allclose(getattr(rf, f), getattr(rs, f), atol=1e-8), f
        assert rf.tube_distance == pytest.approx(rs.tube_distance, abs=1e-9)
        x = A @ x + B @ rf.u + dm.sample(x)
    assert sum(b.solver.reused for b in fast.blocks) > 0 and sum(b.solver.calls for b in slow.blocks) == 30 * 3


def test_closed_loop_with_actuator_lag(design):
    """A 50 ms first-order lag on the applied acceleration stays within the scenario's tracking allowance."""
    for kind in ("tube", "modified"):
        out = simulate(design, kind, steps=50, seed=2, actuator_lag_s=0.05)
        assert list(out["status"]) == ["optimal"] * 50 and np.all(out["in_tube"])
        assert out["a"].shape == (51, 3) and np.abs(out["a"][-1]).max() < 0.2
    with pytest.raises(ValueError):
        simulate(design, "tube", steps=2, actuator_lag_s=-1)


def test_tube_mpc_starts_from_the_modified_problem_when_x0_is_outside_X_bar_N(design):
    """x0 in X_N but not in X̄_N: TubeMPC takes x̄[0] from P̌_N(x0) and keeps the tube from the first step."""
    rng = np.random.default_rng(0)
    found = 0
    for _ in range(400):
        x0 = rng.uniform(design.scenario.x_lower, design.scenario.x_upper) * 0.6
        ctrl = TubeMPC(design, x0)
        if ctrl._nominal_feasible(x0) or not design.contains_initial_state(x0):
            continue
        found += 1
        assert not np.allclose(ctrl.x_nominal, x0)
        out = simulate(design, "tube", x0=x0, steps=30, seed=found, disturbance="extreme")
        _check_run(design, out)
        if found == 3:
            break
    assert found == 3
