"""A controller's first-step work done ahead (warm_up), and the age taken to AGE_RESOLUTION_S.

warm_up runs throwaway steps and then leaves the controller as it was: the steps that follow are the very steps
of a controller that never warmed up, and they build no prediction map the warm-up built (the one-off work of a
start left the latency path). A TubeMPC keeps one P̌_N for its anchors outside X̄_N instead of building one per
anchor. Ages that round to the same multiple of AGE_RESOLUTION_S share a prediction map and give the same step."""

from __future__ import annotations

import tomllib
from importlib import resources

import numpy as np
import pytest

import offboard.control.mpc as mpc
import offboard.control.prediction as prediction
from offboard.control.design import TubeDesign
from offboard.control.mpc import ModifiedTubeMPC, TubeMPC
from offboard.control.prediction import AGE_RESOLUTION_S
from offboard.control.scenario import parse_scenario


@pytest.fixture(scope="module")
def design() -> TubeDesign:
    d = tomllib.loads(resources.files("offboard").joinpath("scenarios", "paper.toml").read_text())
    d.update(model={"kind": "first_order_lag", "tau_s": [0.0, 0.0, 0.02], "delay_s": [0.055, 0.055, 0.0]},
             tube={"method": "template"})
    return TubeDesign(parse_scenario(d, "test.toml"))


def _maps() -> int:
    return sum(len(m) for _, m in prediction._SHARED.values())


def _states(design: TubeDesign, n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    x0 = np.asarray(design.scenario.x0, float)
    return [x0 * (1.0 - 0.04 * k) + rng.normal(0.0, 1e-3, 6) for k in range(n)]


def _ages(n: int) -> list[float]:
    rng = np.random.default_rng(6)
    return [0.002 + float(rng.choice([-1.0, 0.0, 1.0])) * AGE_RESOLUTION_S for _ in range(n)]


@pytest.mark.parametrize("cls", [TubeMPC, ModifiedTubeMPC])
def test_warm_up_leaves_the_steps_unchanged_and_builds_their_maps_ahead(design, cls):
    prediction._SHARED.clear()
    make = (lambda: TubeMPC(design, design.scenario.x0)) if cls is TubeMPC else (lambda: ModifiedTubeMPC(design))
    states, t0 = _states(design, 12), 11.2
    cold = make()
    cold_steps = [cold.step(x, t_s=t0 + 0.1 * k, age_s=0.002) for k, x in enumerate(states)]
    prediction._SHARED.clear()
    warm = make()
    took = warm.warm_up(states[0], t_s=3.0, age_s=0.002)
    assert 0.0 < took < 1.0
    assert warm._prev is None and warm._times == [] and warm._plan is None  # the history is as before
    built = _maps()
    assert built > 0
    for k, x in enumerate(states):
        r = warm.step(x, t_s=t0 + 0.1 * k, age_s=0.002)
        c = cold_steps[k]
        assert r.status == c.status
        assert np.allclose(r.u, c.u, atol=1e-9) and np.allclose(r.x_bar_full, c.x_bar_full, atol=1e-9), k
        assert r.in_tube == c.in_tube and (r.residual is None) == (c.residual is None)
        if r.residual is not None:
            assert np.allclose(r.residual, c.residual, atol=1e-12) and r.residual_in_W == c.residual_in_W
    assert _maps() == built  # every map the 12 steps needed was built by the warm-up


def test_tube_mpc_builds_one_modified_problem_for_all_its_anchors(design, monkeypatch):
    ctrl = TubeMPC(design, design.scenario.x0)
    rng = np.random.default_rng(2)
    x_out = None  # a state in X_N but not in X̄_N: its anchor solves P̌_N
    while x_out is None:
        x = rng.uniform(design.scenario.x_lower, design.scenario.x_upper) * 0.9
        if design.contains_initial_state(x) and not ctrl._nominal_feasible(x):
            x_out = x
    made = []
    init = ModifiedTubeMPC.__init__

    def counted(self, *a, **k):
        made.append(1)
        init(self, *a, **k)
    monkeypatch.setattr(mpc.ModifiedTubeMPC, "__init__", counted)
    ctrl._helper = None
    ctrl.warm_up(x_out, t_s=1.0)
    assert len(made) == 1
    for k in range(4):  # a start and stale periods (a second apart), each anchoring at a state outside X̄_N
        ctrl.reset(x_out)
        ctrl.step(x_out, t_s=10.0 + k)
        ctrl.step(x_out * 0.99, t_s=10.5 + k)
    assert len(made) == 1


def test_ages_within_half_the_resolution_share_a_map_and_a_step(design):
    prediction._SHARED.clear()
    a, b = TubeMPC(design, design.scenario.x0), TubeMPC(design, design.scenario.x0)
    states, ages = _states(design, 10), _ages(10)
    ra = [a.step(x, t_s=5.0 + 0.1 * k, age_s=age) for k, (x, age) in enumerate(zip(states, ages, strict=True))]
    built = _maps()
    jitter = np.random.default_rng(8).uniform(-0.45, 0.45, 10) * AGE_RESOLUTION_S
    rb = [b.step(x, t_s=5.0 + 0.1 * k, age_s=age + j)
          for k, (x, age, j) in enumerate(zip(states, ages, jitter, strict=True))]
    assert _maps() == built  # the jittered ages met the maps of the rounded ones
    for r, s in zip(ra, rb, strict=True):
        assert np.array_equal(r.u, s.u)


def test_the_residual_is_what_moves_x_minus_x_bar_off_A_K_when_the_age_changes(design):
    """x̂ₖ₊₁ - x̄ₖ₊₁ = A_K (x̂ₖ - x̄ₖ) + wₖ₊₁ on (p, v) at every step whose command was not clipped, with an age
    that changes from step to step (the base times then are not dt apart): the residual is taken over one dt
    of the model, so a tube that breaks shows a residual outside W (over the base times' own spacing it missed
    the shift of the state along its path, v times the change of age)."""
    import scipy.linalg

    prediction._SHARED.clear()
    ctrl = TubeMPC(design, design.scenario.x0)
    A = scipy.linalg.block_diag(*[a.A for a in design.axes])
    B = scipy.linalg.block_diag(*[a.B for a in design.axes])
    A_K = A + B @ ctrl.K
    pv = prediction.PV9 if design.n_full == 9 else np.arange(6)
    rng = np.random.default_rng(4)
    x = design.full_state(design.scenario.x0)
    prev_e, checked = None, 0
    for k in range(40):
        age = 0.001 * float(rng.integers(1, 6))  # 1-5 ms, changing
        r = ctrl.step(design.pv_part(x), t_s=2.0 + 0.1 * k, age_s=age)
        e = ctrl._prev[0] - r.x_bar_full
        if prev_e is not None and r.residual is not None:
            assert np.allclose(e[pv], (A_K @ prev_e)[pv] + r.residual, atol=1e-9), (k, e[pv] - (A_K @ prev_e)[pv])
            checked += 1
        unclipped = np.allclose(r.u, r.u_bar + ctrl.K @ e, atol=1e-12)
        prev_e = e if unclipped else None
        x = A @ x + B @ r.u + design.full_state(rng.normal(0.0, 1e-4, 6))
    assert checked >= 30
