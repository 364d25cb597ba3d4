"""The estimate's error process (sim/autopilot/estimate_noise.py) and the split of W into the model's part and the
estimator's one-step change (offboard/identify/split_w.py), against their closed forms."""

import math

import numpy as np
import pytest

from offboard.identify.readers import Flight, States
from offboard.identify.residual_set import fit_set
from offboard.identify.split_w import error_box, estimation_steps, gaussian_tail, summed_box
from sim.autopilot.estimate_noise import PRESETS, EstimateNoise, autocorrelation


def _series(preset: str, seconds: float, dt: float = 0.01, seed: int = 4) -> np.ndarray:
    n = EstimateNoise(preset, seed)
    out = np.empty((int(seconds / dt), 6))
    for k in range(len(out)):
        n.step(dt)
        out[k] = n.position + n.velocity
    return out


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["px4-sih", "mocap"])
def test_noise_has_the_preset_sigma_and_the_smooth_autocorrelation(preset):
    E = _series(preset, 1500.0)
    spec = PRESETS[preset]
    assert np.allclose(E.std(axis=0), spec["sigma"], rtol=0.1), E.std(axis=0)
    for lag_s in (0.1, 1.0, 2.0):
        L = int(round(lag_s / 0.01))
        rho = [np.corrcoef(E[:-L, i], E[L:, i])[0, 1] for i in range(6)]
        want = [autocorrelation(lag_s, t) for t in spec["tau"]]
        assert np.allclose(rho, want, atol=0.08), (lag_s, rho, want)
    # smooth, as an EKF's error: the one-step (0.1 s) change is a small part of the error itself
    d = E[10:] - E[:-10]
    assert np.all(d.std(axis=0) < 0.25 * E.std(axis=0))


@pytest.mark.slow
def test_noise_statistics_do_not_depend_on_the_tick():
    a, b = _series("mocap", 1000.0, 0.01), _series("mocap", 1000.0, 0.02)
    assert np.allclose(a.std(axis=0), b.std(axis=0), rtol=0.15)
    da, db = a[10:] - a[:-10], b[5:] - b[:-5]  # 0.1 s apart in both
    assert np.allclose(da.std(axis=0), db.std(axis=0), rtol=0.15)


def test_off_is_zero_and_a_seed_repeats():
    assert not np.any(_series("off", 1.0))
    assert np.array_equal(_series("mocap", 5.0, seed=9), _series("mocap", 5.0, seed=9))
    assert not np.array_equal(_series("mocap", 5.0, seed=9), _series("mocap", 5.0, seed=10))


def _flight(seconds=400.0, rate=50.0, sp=0.01, sv=0.02, seed=0) -> Flight:
    """A vehicle hovering at 3 m (truth constant) whose estimate carries white errors of sigma (sp, sv)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / rate)
    p = np.tile([0.0, 0.0, 3.0], (len(t), 1))
    v = np.zeros((len(t), 3))
    truth = States(t, p, v)
    est = States(t, p + sp * rng.standard_normal(p.shape), v + sv * rng.standard_normal(v.shape))
    return Flight("hover", "tlog", np.array([0.0]), np.zeros((1, 3)), [], est, truth)


def test_estimation_step_recovers_the_closed_form_sigma():
    dt, sp, sv = 0.1, 0.01, 0.02
    fl = _flight(sp=sp, sv=sv)
    fl.truth.p[0, 2] = 0.0  # the truth's first sample on the ground: airborne from then on
    steps = estimation_steps([fl], dt, sigmas=5.0)
    want_p = math.sqrt(2 * sp ** 2 + (dt * sv) ** 2)  # d_p = e_p+ - e_p - dt e_v of white errors
    want_v = math.sqrt(2) * sv
    for ax in "xyz":
        st = steps[ax]
        assert st.n > 15000
        assert st.sigma[0] == pytest.approx(want_p, rel=0.05) and st.sigma[1] == pytest.approx(want_v, rel=0.05)
        assert np.allclose(st.upper, st.median + 5 * st.sigma) and np.allclose(st.lower, st.median - 5 * st.sigma)
    assert estimation_steps([Flight("x", "tlog", np.zeros(1), np.zeros((1, 3)), [], fl.estimate, None)], dt) is None


def test_w_is_the_box_sum_and_e_the_spread():
    rng = np.random.default_rng(1)
    model = fit_set(rng.uniform(-1, 1, (400, 2)) * [0.002, 0.03], None, 0.995, 0.1, 4, symmetric=True)
    fl = _flight()
    fl.truth.p[0, 2] = 0.0
    st = estimation_steps([fl], 0.1, 5.0)["x"]
    held = rng.uniform(-1, 1, (300, 2)) * (np.asarray(model.upper) + st.upper) * 0.99
    w = summed_box(model, st, held, 0.995, 0.1)
    assert np.allclose(w.upper, model.upper + st.upper) and np.allclose(w.lower, model.lower + st.lower)
    assert w.held_share == 1.0 and w.contains(np.array([[0.0, 0.0]]))[0]
    assert not w.contains(np.array([[w.upper[0] * 1.01, 0.0]]))[0]
    e = rng.normal([0.003, -0.01], [0.01, 0.02], (5000, 2))
    E = error_box(e[:2500], e[2500:], 5.0, 0.995, 0.1)
    assert np.allclose(E.upper, np.median(e[:2500], 0) + 5 * e[:2500].std(0))
    assert E.held_share > 0.999 and E.lower[0] < 0 < E.upper[0]
    assert gaussian_tail(5.0) == pytest.approx(5.733e-7, rel=1e-3)
