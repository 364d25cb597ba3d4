"""The lag-augmented axis model, the estimation-error tightening, the template RPI tube and the controller's
delay compensation and one-step residuals (offboard/control, sets/template.py)."""

from __future__ import annotations

import tomllib
from importlib import resources

import numpy as np
import pytest
import scipy.linalg

from offboard.control import model
from offboard.control.closed_loop import simulate
from offboard.control.design import TubeDesign
from offboard.control.mpc import ModifiedTubeMPC, TubeMPC
from offboard.control.scenario import parse_scenario
from offboard.errors import ConfigError
from sets import Polytope, is_rpi, mrpi_outer, template_rpi


def paper_data() -> dict:
    return tomllib.loads(resources.files("offboard").joinpath("scenarios", "paper.toml").read_text())


def scenario(**sections):
    d = paper_data()
    for k, v in sections.items():
        d[k] = v
    return parse_scenario(d, "test.toml")


@pytest.fixture(scope="module")
def lag_design():
    # per axis: a lag on x and z, none on y (tau 0: the double integrator in (p, v, a) form)
    return TubeDesign(scenario(model={"kind": "first_order_lag", "tau_s": [0.05, 0.0, 0.02]},
                               tube={"method": "template"}))


def test_first_order_lag_is_the_exact_zero_order_hold():
    tau, dt = 0.07, 0.1
    A, B = model.first_order_lag(dt, tau)
    Ac = np.array([[0, 1, 0], [0, 0, 1], [0, 0, -1 / tau]])
    Bc = np.array([[0], [0], [1 / tau]])
    M = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((1, 4))]]) * dt)
    assert np.allclose(A, M[:3, :3], atol=1e-14) and np.allclose(B, M[:3, 3:], atol=1e-14)
    A2, B2 = model.first_order_lag(dt, 1e-5)  # a vanishing lag is the double integrator
    Ad, Bd = model.double_integrator(dt)
    assert np.allclose(A2[:2, :2], Ad) and np.allclose(B2[:2], Bd, atol=1e-4)


@pytest.mark.parametrize("sections, needle", [
    (dict(model={"kind": "second_order"}), "[model] kind"),
    (dict(model={"kind": "double_integrator", "tau_s": 0.1}), "applies to kind"),
    (dict(model={"kind": "first_order_lag"}), "[model] tau_s: missing"),
    (dict(model={"kind": "first_order_lag", "tau_s": -1}), "[model] tau_s"),
    (dict(model={"kind": "first_order_lag", "tau_s": [0.1, 0.1]}), "[model] tau_s"),
    (dict(model={"kind": "double_integrator", "delay_s": [0.1, -0.1, 0]}), "[model] delay_s"),
    (dict(model={"kind": "first_order_lag", "tau": 0.1}), "did you mean 'tau_s'"),
    (dict(model={"kind": "first_order_lag", "tau_s": 0.1, "structure": "coupled"}), "per axis"),
    (dict(estimation={"e_lower": [-0.01, -0.01]}), "e_upper: missing"),
    (dict(estimation={"e_lower": [0.01, -0.01], "e_upper": [0.01, 0.01]}), "must contain 0"),
])
def test_bad_model_and_estimation_sections_say_what_to_do(sections, needle):
    with pytest.raises(ConfigError) as e:
        scenario(**sections)
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.slow
def test_template_rpi_is_rpi_and_contains_the_minimal_rpi_set():
    A, B = model.first_order_lag(0.1, 0.05)
    K = model.place_poles(A, B, [0.7, 0.6, float(A[2, 2])])
    AK = A + B @ K
    W = Polytope.box([-0.004, -0.02, -1e-6], [0.004, 0.02, 1e-6])
    r = template_rpi(AK, W, K=K)
    assert r.rpi and len(r.Z.b) < 80
    assert is_rpi(r.Z, AK, W)  # the library's independent check
    # the minimal RPI set's outer approximation: Z must contain (almost all of) it; compare supports
    A2, B2 = model.double_integrator(0.1)
    K2 = model.place_poles(A2, B2, [0.7, 0.6])
    W2 = Polytope.box([-0.004, -0.02], [0.004, 0.02])
    Z2 = template_rpi(A2 + B2 @ K2, W2, K=K2).Z
    Zm = mrpi_outer(A2 + B2 @ K2, W2, 1e-4).Z
    for d in np.random.default_rng(0).normal(size=(50, 2)):
        assert Z2.support(d) >= Zm.support(d) / (1 + 1e-4) - 1e-9


def test_estimation_error_tightens_X_bar_by_its_support():
    base = TubeDesign(scenario())
    e = [0.003, 0.02]
    withE = TubeDesign(scenario(estimation={"e_lower": [-e[0], -e[1]], "e_upper": e}))
    for a0, a1 in zip(base.axes, withE.axes, strict=True):
        assert np.allclose(a0.Z.b, a1.Z.b) and np.allclose(a0.u_bar_bound, a1.u_bar_bound)  # Ū: KZ only
        for k, d in enumerate(np.eye(2)):
            assert a1.X_bar.support(d) == pytest.approx(a0.X_bar.support(d) - e[k], abs=1e-9)


def test_E_too_large_for_X_is_refused_naming_it():
    with pytest.raises(ConfigError) as err:
        TubeDesign(scenario(estimation={"e_lower": [-0.3, -0.01], "e_upper": [0.3, 0.01]}))
    assert "Z ⊄ X" in str(err.value) and "⊕ (-E)" in str(err.value)


@pytest.mark.slow
def test_lag_design_has_three_state_axes_in_json(lag_design):
    d = lag_design.to_dict(vertices=False)
    assert d["model"]["kind"] == "first_order_lag" and d["model"]["states"] == ["p", "v", "a"]
    ax = d["axes"]["y"]
    assert np.array(ax["A"]).shape == (3, 3) and np.array(ax["B"]).shape == (3, 1)
    assert np.array(ax["K"]).shape == (1, 3)
    # K keeps the lag's own pole
    a = lag_design.axes[0]
    eig = np.sort(np.linalg.eigvals(a.A + a.B @ a.K).real)
    assert np.allclose(eig, np.sort([0.7, 0.6, np.exp(-0.1 / 0.05)]), atol=1e-9)
    assert np.allclose(lag_design.axes[1].A[:2, :2], model.double_integrator(0.1)[0])  # tau 0 on y


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["tube", "modified"])
def test_lag_closed_loop_stays_in_the_tube_and_every_residual_is_the_injected_w(lag_design, kind):
    out = simulate(lag_design, kind, steps=80, seed=3, disturbance="extreme")
    assert out["in_tube"].all() and set(out["status"]) == {"optimal"}
    # re-run step by step to read the residuals: they equal the injected w exactly (same model, no noise)
    x = lag_design.scenario.x0.copy()
    ctrl = TubeMPC(lag_design, x) if kind == "tube" else ModifiedTubeMPC(lag_design)
    A = scipy.linalg.block_diag(*[a.A for a in lag_design.axes])
    B = scipy.linalg.block_diag(*[a.B for a in lag_design.axes])
    xf = lag_design.full_state(x)
    rng = np.random.default_rng(1)
    W_box = [a.W_pv.vertices for a in lag_design.axes]
    prev_w = None
    for _k in range(40):
        r = ctrl.step(lag_design.pv_part(xf))
        assert r.in_tube and r.z_gauge <= 1 + 1e-6  # QP tolerance on the facet of Z
        if prev_w is None:
            assert r.residual is None
        else:
            assert r.residual_in_W is True and np.allclose(r.residual, prev_w, atol=1e-9)
        w = np.concatenate([V[rng.integers(len(V))] for V in W_box])
        wf = lag_design.full_state(w)
        xf = A @ xf + B @ r.u + wf
        prev_w = w


def test_a_residual_outside_W_is_reported():
    d = TubeDesign(scenario())
    ctrl = ModifiedTubeMPC(d)
    x = d.scenario.x0.copy()
    A, B = model.coupled_model(d.dt)
    r = ctrl.step(x)
    x = A @ x + B @ r.u + np.array([0, 0.2, 0, 0, 0, 0])  # a 0.2 m/s kick: far outside W
    r = ctrl.step(x)
    assert r.residual_in_W is False and r.residual[1] == pytest.approx(0.2, abs=1e-9)


def _delayed_plant_run(design, delays, steps=30, age_s=0.0):
    """The double integrator whose input acts delays[i] + age_s late on axis i; the controller measures at
    t_k = k dt and is told the measurement's age."""
    dt = design.dt
    ctrl = ModifiedTubeMPC(design)
    x = design.scenario.x0.copy()
    u_prev = np.zeros(3)
    res = []
    for k in range(steps):
        r = ctrl.step(x, t_s=k * dt, age_s=age_s)
        res.append(r)
        for i, d in enumerate(delays):
            d = d + age_s
            A1, B1 = model.double_integrator(d)
            A2, B2 = model.double_integrator(dt - d)
            xi = x[2 * i:2 * i + 2]
            x[2 * i:2 * i + 2] = A2 @ (A1 @ xi + B1[:, 0] * u_prev[i]) + B2[:, 0] * r.u[i]
        u_prev = r.u
    return res


@pytest.mark.parametrize("delays, age", [((0.04, 0.04, 0.04), 0.0), ((0.04, 0.0, 0.02), 0.03)])
def test_delay_compensation_predicts_the_state_the_command_meets(delays, age):
    delayed = TubeDesign(scenario(model={"kind": "double_integrator", "delay_s": list(delays)}))
    plain = TubeDesign(scenario())
    comp = _delayed_plant_run(delayed, delays, age_s=age)
    raw = _delayed_plant_run(plain, delays)
    w_comp = max(np.abs(r.residual).max() for r in comp[1:])
    w_raw = max(np.abs(r.residual).max() for r in raw[1:])
    assert w_comp < 1e-9  # the prediction is exact: no residual left
    assert w_raw > 1e-3  # without it the delay shows up as a disturbance


def test_irregular_period_gives_no_residual():
    d = TubeDesign(scenario())
    ctrl = ModifiedTubeMPC(d)
    x = d.scenario.x0.copy()
    ctrl.step(x, t_s=0.0)
    r = ctrl.step(x, t_s=0.1)
    assert r.residual is not None
    r = ctrl.step(x, t_s=0.35)  # a stale period (a lost sample)
    assert r.residual is None and r.residual_in_W is None


def test_tube_mpc_anchors_its_nominal_again_after_a_stale_period_and_only_then():
    """A stale period (the vehicle held the last command, not u = ū + K(x - x̄)) moves x - x̄ by a step no W
    bounds: TubeMPC then anchors x̄ at the measured state again, as at its start, and the tube holds from there.
    After a regular period the same jump is the flight's: x̄ stays, and the step is reported outside the tube."""
    d = TubeDesign(scenario())
    A, B = model.axis_model(d.dt, "double_integrator", 0.0)
    A6, B6 = scipy.linalg.block_diag(A, A, A), scipy.linalg.block_diag(B, B, B)
    kick = np.array([0.0, 0.25, 0.0, -0.25, 0.0, 0.2])  # m/s on each velocity: far outside Z

    def fly(stale: bool):
        ctrl = TubeMPC(d, d.scenario.x0)
        x, k = d.scenario.x0.copy(), 0
        for _ in range(5):
            r = ctrl.step(x, t_s=k * d.dt)
            assert r.in_tube
            x, k = A6 @ x + B6 @ r.u, k + 1
        if stale:  # the sample at k is lost: the vehicle flies r.u for a second period
            x, k = A6 @ x + B6 @ r.u, k + 1
        return ctrl.step(x + kick, t_s=k * d.dt), x + kick

    r, x = fly(stale=True)
    assert r.in_tube and r.residual is None and np.allclose(r.x_bar, x)
    r, x = fly(stale=False)
    assert not r.in_tube and r.residual is not None and not r.residual_in_W
