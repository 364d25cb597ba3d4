"""TubeDesign: everything the two tube MPC controllers need, computed once from a scenario (paper 3 to 6).

Per axis (when X, U and W are boxes, as in the paper) or for the coupled 6-D model (general half-spaces):
K (pole placement or LQR), W, Z (rpi_sequence Z_i or mrpi_outer), X̄ = X ⊖ Z (10), Ū = U ⊖ KZ (11), K_f,
Q_f (condition 14), X̄_f = max positively invariant subset of {x̄ ∈ X̄ : K_f x̄ ∈ Ū} under A + BK_f (6.2),
X̄_N (5.2) and X_N = X̄_N ⊕ Z (4.2). All sets are in paper axes RELATIVE TO THE REFERENCE (x - r).

Coupled 6-D model: K = diag(K_x, K_y, K_z) (the same poles on each axis, or a 6-D LQR gain), and
Z = Z_x × Z_y × Z_z with Z_i the per-axis set of the per-axis disturbance box of W: A_K is block diagonal, so
the product is RPI for the product W, which contains the coupled W (conservative when W is truly
coupled, exact for a box scenario). X̄, X̄_f and the QP are genuinely 6-D; X̄_N is not computed in 6-D
(contains_initial_state solves the feasibility LP instead).

The axis model ([model] kind) is the paper's double integrator (state (p, v)) or the first-order lag (state
(p, v, a), a the achieved acceleration, see model.first_order_lag). For the lag the disturbance enters (p, v)
only (the lag state is the controller's own, computed from its commands), and the 3-D sets carry a
1e-6 m/s^2 thickness in a (W_A_THICKNESS) so that they stay full-dimensional for the set library.

Output feedback on the vehicle's estimate (Mayne, Raković, Findeisen and Allgöwer 2006, with their observer
replaced by the vehicle's own estimator, x̂ = y): the controller acts on the estimate x̂, W bounds the one-step
residual of x̂ itself (x̂+ - A x̂ - B u, what a flight log measures), and E ([estimation]) bounds the estimation
error x̂ - x. Then x̂ - x̄ ∈ Z, and the true x ∈ x̄ ⊕ Z ⊕ (-E), so the tightening is X̄ = X ⊖ (Z ⊕ (-E)) and
Ū = U ⊖ KZ (u is computed from x̂ alone). With no [estimation] section E = {0}: the paper's state feedback.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike
from scipy.optimize import linprog

from offboard.control import model
from offboard.control.disturbance import axis_W
from offboard.control.model import AXES, AXIS_STATES
from offboard.control.scenario import Scenario, load_scenario
from offboard.errors import ConfigError
from sets import Polytope, feasible_set, max_positive_invariant, mrpi_outer, rpi_sequence, template_rpi

W_A_THICKNESS = 1e-6  # m/s^2: half-width of the lag models' W along a (keeps Z full-dimensional)
Q_A_WEIGHT = 1e-3  # weight on the lag state a in the axis Q (keeps Q positive definite; a is not a goal)

SupportFn = Callable[[np.ndarray], np.ndarray]  # directions (k, n) -> support values (k,)
T = TypeVar("T")


@dataclass
class AxisDesign:
    """The design of one block: an axis "x" | "y" | "z" (2-D) or "coupled" (6-D)."""

    name: str
    state_index: tuple[int, ...]  # indices of this block's states in the 6-vector (p_x, v_x, p_y, v_y, p_z, v_z)
    input_index: tuple[int, ...]  # indices of its inputs in (u_x, u_y, u_z)
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    K_f: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    Q_f: np.ndarray
    W: Polytope
    X: Polytope
    U: Polytope
    Z: Polytope
    X_bar: Polytope
    U_bar: Polytope
    X_f: Polytope
    X_N: Polytope | None  # X̄_N (None for the coupled model)
    X_N_full: Polytope | None  # X_N = X̄_N ⊕ Z
    kz_lower: np.ndarray  # KZ lies in the box [kz_lower, kz_upper] (per input)
    kz_upper: np.ndarray
    u_bar_lower: np.ndarray  # Ū box
    u_bar_upper: np.ndarray
    Z_support: SupportFn  # directions (k, n) -> support of Z (cheap, also for the 6-D product)
    mpi_iterations: int = 0
    mpi_stopped_by: str = ""
    X_f_invariant: bool = True  # False only if the Hausdorff rule stopped the MPI iteration early
    timings: dict[str, float] = field(default_factory=dict)
    Z_parts: list[Polytope] = field(default_factory=list)  # per-axis Z of the coupled model's product
    full_index: tuple[int, ...] = ()  # indices of this block's states in the full state vector (n per axis, in order)
    E_lower: np.ndarray | None = None  # estimation error box in (p, v) of this block ((2,) or (6,)); None: {0}
    E_upper: np.ndarray | None = None
    W_pv: Polytope | None = None  # W in (w_p, w_v) (for the lag model W is this times a thin interval in a)

    @property
    def n(self) -> int:
        """States of the block's model: 2 (p, v), 3 (p, v, a) or 6 (coupled)."""
        return int(self.A.shape[0])

    @property
    def pv_index(self) -> list[int]:
        """Positions of the (p, v) states inside the block's state (all of them but the lag states a)."""
        return [k for k in range(self.n) if not (self.n == 3 and k == 2)]

    @property
    def X_pv(self) -> Polytope:
        """X on (p, v) of this block (the box the scenario states)."""
        return self.X if self.n != 3 else self.X.project([0, 1])

    @property
    def Z_pv(self) -> Polytope:
        """Z projected on (p, v) (the tube a plot or a (p, v) measurement sees)."""
        if self.n != 3:
            return self.Z
        Zpv: Polytope | None = getattr(self, "_Z_pv", None)
        if Zpv is None:
            Zpv = self._Z_pv = self.Z.project([0, 1])
        return Zpv

    def z_gauge(self, z: np.ndarray) -> float:
        """min lambda >= 0 with z in lambda Z (Z contains 0 in its interior): <= 1 iff z in Z."""
        return float(max(0.0, np.max(self._ZA @ z / self._Zb)))

    @property
    def u_bar_bound(self) -> np.ndarray:
        """The symmetric bound |ū| <= b of the paper (6.1): min(-Ū lower, Ū upper) per input."""
        bound: np.ndarray = np.minimum(-self.u_bar_lower, self.u_bar_upper)
        return bound

    def tube_margin(self, z: np.ndarray) -> float:
        """max_i (a_i.z - b_i) over Z's unit-normal facets: <= 0 iff z in Z (a distance for one facet)."""
        return float(np.max(self._ZA @ z - self._Zb))

    def __post_init__(self) -> None:
        self._ZA, self._Zb = self.Z.hrep()


def _poles(poles: tuple[float, ...], extra: list[float]) -> tuple[float, ...]:
    """The scenario's two poles of A + BK, plus the lag's own pole for a 3-state axis."""
    return tuple(poles) + tuple(extra)


def _pad(v: np.ndarray, n: int) -> np.ndarray:
    """v (p, v) padded with zeros to n states (the lag state of a reference is 0)."""
    return np.concatenate([v, np.zeros(n - len(v))]) if len(v) < n else v


def _hrep(P: Polytope) -> tuple[np.ndarray, np.ndarray]:
    """P.hrep(): (A, b), unit-norm rows, minimal (the frozen benchmarks/baseline_step.py imports this name)."""
    return P.hrep()


def _lp_redundant(A: np.ndarray, b: np.ndarray, j: int, keep: list[int]) -> bool:
    others = [k for k in keep if k != j]
    r = linprog(-A[j], A_ub=A[others], b_ub=b[others], bounds=[(None, None)] * A.shape[1], method="highs")
    return bool(r.status == 0 and -r.fun <= b[j] + 1e-9)


def _mpi_lp(A_cl: np.ndarray, F: np.ndarray, g: np.ndarray, max_iter: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Maximal positively invariant set in n-D by LPs only (section 6.2, exact stopping rule).

    Used for the coupled 6-D model, where vertex enumeration of the product sets is too costly.
    Ω_{i+1} = Ω_i ∩ {x : F_0 A_cl^(i+1) x <= g_0}; stops when every new row is redundant.
    """
    keep_A, keep_b = F.copy(), g.copy()
    M = np.eye(A_cl.shape[0])
    for it in range(1, max_iter + 1):
        M = A_cl @ M
        newA = F @ M
        added = False
        for j in range(len(g)):
            A_all = np.vstack([keep_A, newA[j:j + 1]])
            b_all = np.concatenate([keep_b, g[j:j + 1]])
            if not _lp_redundant(A_all, b_all, len(b_all) - 1, list(range(len(b_all)))):
                keep_A, keep_b = A_all, b_all
                added = True
        if not added:
            return keep_A, keep_b, it
    return keep_A, keep_b, max_iter


def _timed(timings: dict[str, float], key: str, fn: Callable[[], T]) -> T:
    t0 = time.perf_counter()
    out = fn()
    timings[key] = time.perf_counter() - t0
    return out


@dataclass(frozen=True)
class AxisTube:
    """The reference-independent tube of one paper axis (sections 3 and 6.1): the axis model (A, B), its cost
    (Q, P), K, W, Z, the box [kz_lo, kz_hi] of KZ and the box of Ū = U ⊖ KZ (11), which is empty unless
    u_bar_lo < 0 < u_bar_hi. Nothing is checked here: TubeDesign refuses an empty Ū, the tuning sweep reports it."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    K: np.ndarray
    W_pv: Polytope  # W in (w_p, w_v)
    W: Polytope  # W_pv, times a thin interval in a for the lag model
    Z: Polytope
    kz_lo: np.ndarray  # (1,)
    kz_hi: np.ndarray
    u_bar_lo: np.ndarray  # (1,): U's bounds less KZ's
    u_bar_hi: np.ndarray
    timings: dict[str, float]


def axis_tube(sc: Scenario, i: int) -> AxisTube:
    """K, W, Z (the scenario's [tube] method) and the KZ and Ū boxes of paper axis i (0, 1, 2).

    Raises ConfigError when the template method's set is not RPI."""
    ax = AXES[i]
    A2, B2 = model.axis_model(sc.dt, sc.axis_model, float(sc.tau_s[i]))
    n = A2.shape[0]
    lag_pole = [float(A2[2, 2])] if n == 3 else []  # the lag's own mode is kept by K and K_f
    tm: dict[str, float] = {}
    sx = AXIS_STATES[ax]
    Q = sc.Q[np.ix_(sx, sx)]
    if n == 3:
        Q = scipy.linalg.block_diag(Q, [[Q_A_WEIGHT * float(np.min(np.diag(Q)))]])
    P = sc.P[i:i + 1, i:i + 1]
    K = _timed(tm, "K", lambda: model.place_poles(A2, B2, _poles(sc.k_poles, lag_pole)) if sc.k_poles else
               model.lqr_gain(A2, B2, Q, P))
    W_pv = axis_W(sc, i)
    W = W_pv if n == 2 else W_pv.cartesian_product(Polytope.box([-W_A_THICKNESS], [W_A_THICKNESS]))
    AK = A2 + B2 @ K
    if sc.tube_method == "template":
        res = _timed(tm, "Z", lambda: template_rpi(AK, W, K=K))
        if not res.rpi:
            raise ConfigError(f"scenario {sc.source}: [tube] method = \"template\": the template set is not "
                              f"RPI on axis {ax} (slack {res.slack:.3g}); use method = \"rpi_sequence\"")
        Z = res.Z
    elif sc.tube_method == "rpi_sequence":
        Z = _timed(tm, "Z", lambda: rpi_sequence(AK, W, sc.tube_iterations)[-1])
    else:
        Z = _timed(tm, "Z", lambda: mrpi_outer(AK, W, sc.tube_eps).Z)
    kz_hi = np.array([Z.support(K[0])])
    kz_lo = np.array([-Z.support(-K[0])])
    ul, uu = sc.u_lower[i:i + 1], sc.u_upper[i:i + 1]
    return AxisTube(A=A2, B=B2, Q=Q, P=P, K=K, W_pv=W_pv, W=W, Z=Z, kz_lo=kz_lo, kz_hi=kz_hi, u_bar_lo=ul - kz_lo,
                    u_bar_hi=uu - kz_hi, timings=tm)


@dataclass
class _Static:
    """Reference-independent part of a block: model, gains, W, Z, KZ, Ū."""

    name: str
    sx: tuple[int, ...]
    su: tuple[int, ...]
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    K_f: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    Q_f: np.ndarray
    W: Polytope
    Z: Polytope
    Z_support: SupportFn
    kz_lo: np.ndarray
    kz_hi: np.ndarray
    U: Polytope
    ul: np.ndarray
    uu: np.ndarray
    timings: dict[str, float]
    Z_parts: list[Polytope]
    E_lower: np.ndarray | None = None  # (p, v) box of E for this block
    E_upper: np.ndarray | None = None
    W_pv: Polytope | None = None

    def E_support(self, D: np.ndarray) -> np.ndarray:
        """Support of -E along the rows of D (k, n): max over e in E of -d.e (0 when E = {0}); a lag state
        has no estimation error (it is the controller's own)."""
        D = np.atleast_2d(D)
        if self.E_lower is None or self.E_upper is None:
            return np.zeros(len(D))
        pv = [k for k in range(D.shape[1]) if not (D.shape[1] == 3 and k == 2)]
        Dp = D[:, pv]
        h: np.ndarray = np.sum(np.maximum(-Dp * self.E_lower[None], -Dp * self.E_upper[None]), axis=1)
        return h

    def tight_support(self, D: np.ndarray) -> np.ndarray:
        """Support of Z ⊕ (-E): the amount X ⊖ (Z ⊕ (-E)) takes off each constraint row."""
        h: np.ndarray = self.Z_support(D) + self.E_support(D)
        return h


class TubeDesign:
    """K, Z, X̄, Ū, K_f, Q_f, X̄_f, X̄_N for a scenario; see the module docstring.

    design.axes: list of AxisDesign ("x", "y", "z"), or one "coupled" AxisDesign for the 6-D model.
    """

    def __init__(self, scenario: Scenario, reference: ArrayLike | None = None,
                 _static: list[_Static] | None = None) -> None:
        self.scenario = scenario
        self.dt = scenario.dt
        self.N = scenario.N
        self.coupled = scenario.coupled
        self.reference = np.array(scenario.reference if reference is None else reference, float).reshape(3)
        self._static = _static if _static is not None else self._build_static()
        if _static is None:
            self._check_Z_in_X()
        self.check_reference(self.reference)
        self.axes = [self._build_block(s) for s in self._static]

    # ----------------------------------------------------------------------------------- construction
    @classmethod
    def from_scenario(cls, path: str | Path | None = None, *, k_poles: tuple[float, ...] | None = None,
                      kf_poles: tuple[float, ...] | None = None) -> TubeDesign:
        """Design from a scenario file (None: the paper's scenario), optionally with other pole sets."""
        sc = load_scenario(path).with_poles(k_poles, kf_poles)
        return cls(sc)

    def with_reference(self, r: ArrayLike) -> TubeDesign:
        """The same design regulating to another reference r (3,) (paper axes about the reference point):
        K, W, Z and Ū are kept; X, X̄, X̄_f and X̄_N are shifted and recomputed. Raises ConfigError if
        the shifted constraints exclude r."""
        return TubeDesign(self.scenario, reference=r, _static=self._static)

    def _build_static(self) -> list[_Static]:
        sc = self.scenario
        per_axis = []
        for i, ax in enumerate(AXES):
            t = axis_tube(sc, i)
            A2, B2, Q, P, Z = t.A, t.B, t.Q, t.P, t.Z
            lag_pole = [float(A2[2, 2])] if A2.shape[0] == 3 else []  # the lag's own mode is kept by K_f
            K_f = (model.place_poles(A2, B2, _poles(sc.kf_poles, lag_pole)) if sc.kf_poles else
                   model.lqr_gain(A2, B2, Q, P))
            ul, uu = sc.u_lower[i:i + 1], sc.u_upper[i:i + 1]
            if not (t.u_bar_lo[0] < 0 < t.u_bar_hi[0]):
                raise ConfigError(
                    f"scenario {sc.source}: KZ ⊄ U on axis {ax}: K(x - x̄) spans [{t.kz_lo[0]:.3f}, {t.kz_hi[0]:.3f}] "
                    f"m/s^2 but U is [{ul[0]}, {uu[0]}]; use slower [feedback] k_poles, a larger U or a smaller "
                    "[disturbance]")
            Q_f = model.terminal_cost(A2, B2, K_f, Q, P)
            sx = AXIS_STATES[ax]
            el = eu = None
            if sc.e_lower is not None and sc.e_upper is not None:
                el, eu = sc.e_lower[list(sx)], sc.e_upper[list(sx)]
            per_axis.append(_Static(
                name=ax, sx=sx, su=(i,), A=A2, B=B2, K=t.K, K_f=K_f, Q=Q, P=P, Q_f=Q_f, W=t.W, Z=Z,
                Z_support=Z.support, kz_lo=t.kz_lo, kz_hi=t.kz_hi, U=Polytope.box(ul, uu), ul=t.u_bar_lo,
                uu=t.u_bar_hi, timings=dict(t.timings), Z_parts=[Z], E_lower=el, E_upper=eu, W_pv=t.W_pv))
        if not self.coupled:
            return per_axis
        # coupled 6-D model (double integrator only: the scenario refuses the lag with it)
        A6, B6 = model.coupled_model(sc.dt)
        tm = {k: sum(s.timings.get(k, 0.0) for s in per_axis) for k in ("K", "Z")}
        if sc.k_poles:
            K6 = scipy.linalg.block_diag(*[s.K for s in per_axis])
        else:
            raise ConfigError(f"scenario {sc.source}: [feedback] k: \"lqr\" is not supported by the coupled model "
                              "(its Z is the product of per-axis sets); give k_poles")
        if sc.kf_poles:
            Kf6 = scipy.linalg.block_diag(*[s.K_f for s in per_axis])
        else:
            Kf6 = model.lqr_gain(A6, B6, sc.Q, sc.P)
        Z6 = Polytope.product([s.Z for s in per_axis])
        W6 = Polytope.product([s.W for s in per_axis])
        supports = [s.Z_support for s in per_axis]

        def z6_support(D: np.ndarray) -> np.ndarray:
            D = np.atleast_2d(D)
            h: np.ndarray = supports[0](D[:, 0:2]) + supports[1](D[:, 2:4]) + supports[2](D[:, 4:6])
            return h

        Q_f6 = model.terminal_cost(A6, B6, Kf6, sc.Q, sc.P)
        kz_lo = np.concatenate([s.kz_lo for s in per_axis])
        kz_hi = np.concatenate([s.kz_hi for s in per_axis])
        return [_Static(
            name="coupled", sx=tuple(range(6)), su=(0, 1, 2), A=A6, B=B6, K=K6, K_f=Kf6, Q=sc.Q, P=sc.P,
            Q_f=Q_f6, W=W6, Z=Z6, Z_support=z6_support, kz_lo=kz_lo, kz_hi=kz_hi,
            U=Polytope.box(sc.u_lower, sc.u_upper), ul=sc.u_lower - kz_lo, uu=sc.u_upper - kz_hi, timings=tm,
            Z_parts=[s.Z for s in per_axis], E_lower=sc.e_lower, E_upper=sc.e_upper, W_pv=W6)]

    def _state_constraints(self, st: _Static, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """H-rep (A, b) of X for this block, relative to the reference (x - r)."""
        sc = self.scenario
        r6 = np.zeros(6)
        r6[[0, 2, 4]] = reference
        idx = list(st.sx)
        n = len(idx)
        A = np.vstack([np.eye(n), -np.eye(n)])
        b = np.concatenate([sc.x_upper[idx] - r6[idx], -(sc.x_lower[idx] - r6[idx])])
        if st.A.shape[0] == 3:  # the lag state: a follows u in U, so a in [u_lower, u_upper] always
            i = st.su[0]
            A = np.vstack([np.hstack([A, np.zeros((2 * n, 1))]), [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
            b = np.concatenate([b, [sc.u_upper[i], -sc.u_lower[i]]])
        if st.name == "coupled" and len(sc.halfspaces_b):
            A = np.vstack([A, sc.halfspaces_A])
            b = np.concatenate([b, sc.halfspaces_b - sc.halfspaces_A @ r6])
        return A, b

    def _build_block(self, st: _Static) -> AxisDesign:
        sc = self.scenario
        tm = dict(st.timings)
        AXh, bXh = self._state_constraints(st, self.reference)
        X = Polytope(AXh, bXh)
        nrm = np.linalg.norm(AXh, axis=1)
        t0 = time.perf_counter()
        hz = st.tight_support(AXh)
        X_bar = Polytope(AXh, bXh - hz)  # X ⊖ (Z ⊕ (-E)) (10): b_i - h_Z(a_i) - h_{-E}(a_i)
        tm["X_bar"] = time.perf_counter() - t0
        U_bar = Polytope.box(st.ul, st.uu)
        AUb = np.vstack([np.eye(len(st.ul)), -np.eye(len(st.ul))])
        bUb = np.concatenate([st.uu, -st.ul])
        F0 = np.vstack([AXh, AUb @ st.K_f])
        g0 = np.concatenate([bXh - hz, bUb])
        AKf = st.A + st.B @ st.K_f
        t0 = time.perf_counter()
        if st.name == "coupled":
            FA, Fb, iters = _mpi_lp(AKf, F0 / np.linalg.norm(F0, axis=1)[:, None],
                                    g0 / np.linalg.norm(F0, axis=1), sc.terminal_max_iter)
            X_f = Polytope(FA, Fb)
            stopped = "exact" if iters < sc.terminal_max_iter else "max_iter"
            invariant = stopped == "exact"
        else:
            res = max_positive_invariant(AKf, Polytope(F0, g0), rule=sc.terminal_rule, tol=sc.terminal_tol,
                                         max_iter=sc.terminal_max_iter)
            X_f, iters, stopped, invariant = res.set, res.iterations, res.stopped_by, bool(res.invariant)
        tm["X_f"] = time.perf_counter() - t0
        if X_f.is_empty:
            raise ConfigError(f"scenario {sc.source}: X̄_f is empty on axis {st.name}; use faster [feedback] "
                              "kf_poles or a smaller [disturbance]")
        X_N = X_N_full = None
        if st.name != "coupled":
            t0 = time.perf_counter()
            X_N = feasible_set(st.A, st.B, X_bar, U_bar, X_f, sc.N).X_N
            tm["X_N"] = time.perf_counter() - t0
            X_N_full = X_N + st.Z
        del nrm
        return AxisDesign(
            name=st.name, state_index=st.sx, input_index=st.su, A=st.A, B=st.B, K=st.K, K_f=st.K_f, Q=st.Q,
            P=st.P, Q_f=st.Q_f, W=st.W, X=X, U=st.U, Z=st.Z, X_bar=X_bar, U_bar=U_bar, X_f=X_f, X_N=X_N,
            X_N_full=X_N_full, kz_lower=st.kz_lo, kz_upper=st.kz_hi, u_bar_lower=st.ul, u_bar_upper=st.uu,
            Z_support=st.Z_support, mpi_iterations=int(iters), mpi_stopped_by=str(stopped),
            X_f_invariant=invariant, timings=tm,
            Z_parts=st.Z_parts, full_index=self._full_index(st), E_lower=st.E_lower, E_upper=st.E_upper,
            W_pv=st.W_pv)

    def _full_index(self, st: _Static) -> tuple[int, ...]:
        if st.name == "coupled":
            return tuple(range(6))
        n = st.A.shape[0]
        i = st.su[0]
        return tuple(range(n * i, n * i + n))

    # ----------------------------------------------------------------------------------- the full state
    @property
    def n_axis(self) -> int:
        """States per axis: 2 (double integrator: p, v) or 3 (first-order lag: p, v, a)."""
        return self.scenario.n_axis

    @property
    def n_full(self) -> int:
        """Length of the full state vector: 6, or 9 for the lag model ((p, v, a) per axis, axis by axis)."""
        return 3 * self.n_axis

    def full_state(self, x: ArrayLike, a: ArrayLike | None = None) -> np.ndarray:
        """The full state from a (p, v) 6-vector and the lag states a (3,) (None: 0); x of length n_full passes."""
        x = np.asarray(x, float).reshape(-1)
        if self.n_axis == 2 or len(x) == self.n_full:
            return x.reshape(self.n_full).copy()
        out = np.zeros(9)
        out[[0, 1, 3, 4, 6, 7]] = x.reshape(6)
        if a is not None:
            out[[2, 5, 8]] = np.asarray(a, float).reshape(3)
        return out

    def pv_part(self, x_full: ArrayLike) -> np.ndarray:
        """The (p, v) 6-vector of a full state (or of an (k, n_full) array of them)."""
        x_full = np.asarray(x_full, float)
        if self.n_axis == 2:
            return x_full.copy()
        return x_full[..., [0, 1, 3, 4, 6, 7]]

    def W_contains(self, w6: ArrayLike, tol: float = 1e-9) -> bool:
        """The one-step residual w (6,) = (w_p, w_v) per axis lies in W."""
        w6 = np.asarray(w6, float).reshape(6)
        for a in self.axes:
            Wp = a.W_pv if a.W_pv is not None else a.W
            if not Wp.contains(w6[list(a.state_index)], tol=tol):
                return False
        return True

    def z_gauge(self, x: ArrayLike, x_bar: ArrayLike) -> float:
        """min lambda with x - x̄ in lambda Z over the blocks (<= 1 iff x is in the tube); full states or 6-vectors
        (a = 0)."""
        z = self.full_state(x) - self.full_state(x_bar)
        return max(a.z_gauge(z[list(a.full_index)]) for a in self.axes)

    # ----------------------------------------------------------------------------------- queries
    @property
    def K(self) -> np.ndarray:
        """The 3x6 tube gain K of eq. (8) (block diagonal per axis)."""
        K = np.zeros((3, 6))
        for a in self.axes:
            K[np.ix_(a.input_index, a.state_index)] = a.K
        return K

    @property
    def u_lower(self) -> np.ndarray:
        return self.scenario.u_lower.copy()

    @property
    def u_upper(self) -> np.ndarray:
        return self.scenario.u_upper.copy()

    def _check_Z_in_X(self) -> None:
        """The remark of section 3: Z ⊂ X (in its interior) is needed for a nonempty X̄ = X ⊖ Z."""
        sc = self.scenario
        for st in self._static:
            A, b = self._state_constraints(st, np.zeros(3))
            hz = st.tight_support(A)
            bad = np.where(hz >= b - 1e-9)[0]
            if len(bad) == 0:
                continue
            j = int(bad[0])
            n = len(st.sx)
            lag = st.A.shape[0] == 3
            with_e = " ⊕ (-E)" if st.E_lower is not None else ""
            if lag and j >= 2 * n:  # the lag state's row: a in U
                i = st.su[0]
                what = (f"the tube Z spans a_{AXES[i]} up to {hz[j]:.3f} m/s^2 but U allows [{sc.u_lower[i]:g}, "
                        f"{sc.u_upper[i]:g}]")
            elif j < 2 * n:  # a box row: name the state and both extents
                k = j % n
                i = st.sx[k]
                name = ("p_" if i % 2 == 0 else "v_") + AXES[i // 2]
                e = np.zeros(st.A.shape[0])
                e[k] = 1.0
                zlo, zhi = -float(st.tight_support(-e[None])[0]), float(st.tight_support(e[None])[0])
                what = (f"the tube Z{with_e} spans {name} in [{zlo:.3f}, {zhi:.3f}] but [constraints] x_lower/x_upper "
                        f"allow [{sc.x_lower[i]:g}, {sc.x_upper[i]:g}]")
            else:
                what = (f"the tube Z reaches {hz[j]:.3f} along [constraints] halfspace[{j - 2 * n}] but b = {b[j]:g}"
                        " (x_lower/x_upper and the half-spaces must contain Z)")
            raise ConfigError(f"scenario {sc.source}: Z ⊄ X on {st.name}: {what}; enlarge X, or shrink Z with "
                              "faster [feedback] k_poles or a smaller [disturbance]")

    def check_reference(self, r: ArrayLike) -> None:
        """Raise ConfigError unless the state r_s = (r_x, 0, r_y, 0, r_z, 0) lies inside X ⊖ Z (the shifted
        constraints must contain the reference with the whole tube around it)."""
        r = np.asarray(r, float).reshape(-1)
        if r.shape != (3,) or not np.all(np.isfinite(r)):
            raise ConfigError(f"reference: must be 3 finite numbers (paper axes x, y, z up), got {r.tolist()}")
        r6 = np.zeros(6)
        r6[[0, 2, 4]] = r
        for st in self._static:
            A, b = self._state_constraints(st, np.zeros(3))
            margin = b - st.tight_support(A) - A @ _pad(r6[list(st.sx)], A.shape[1])
            if np.any(margin <= 1e-9):
                j = int(np.argmin(margin))
                if st.name == "coupled" or j >= 2 * len(st.sx):
                    what = f"violates constraint row {j} of X ⊖ Z by {-margin[j]:.3f}"
                else:
                    what = self._axis_range_text(st, A, b)
                raise ConfigError(f"reference: {tuple(round(float(v), 4) for v in r)} is outside the state "
                                  f"constraints shrunk by the tube (X ⊖ Z) on {st.name}: {what}; choose a "
                                  "reference inside")

    def _axis_range_text(self, st: _Static, A: np.ndarray, b: np.ndarray) -> str:
        hz = st.tight_support(A)
        parts = []
        for k, i in enumerate(st.sx):
            if i % 2 == 0:
                lo, hi = -(b[len(st.sx) + k] - hz[len(st.sx) + k]), b[k] - hz[k]
                parts.append(f"p_{AXES[i // 2]} must be in ({lo:.3f}, {hi:.3f}) m")
        return ", ".join(parts)

    def require_invariant_terminal_set(self) -> None:
        """Refuse to fly (ConfigError) a design whose X̄_f the MPI iteration did not prove invariant (stopped
        by [terminal] max_iter, or early by the Hausdorff rule): recursive feasibility, the tube MPC's
        guarantee, then does not hold. `fly` and `demo` call this before anything is armed."""
        bad = [a for a in self.axes if not a.X_f_invariant]
        if not bad:
            return
        sc, a = self.scenario, bad[0]
        raise ConfigError(
            f"scenario {sc.source}: [terminal]: X̄_f is not invariant on axis {', '.join(b.name for b in bad)} (the "
            f"iteration stopped by {a.mpi_stopped_by} after {a.mpi_iterations} of max_iter = {sc.terminal_max_iter}"
            f", rule = {sc.terminal_rule!r}), so recursive feasibility is not guaranteed; refusing to fly: raise "
            "[terminal] max_iter (e.g. 200) or use rule = \"exact\"")

    def contains_initial_state(self, x: ArrayLike) -> bool:
        """x relative to the reference (6,, the lag states 0, or the full state) is in X_N = X̄_N ⊕ Z, the feasible
        set of P̌_N (4.2)."""
        x = self.full_state(x)
        if not np.all(np.isfinite(x)):
            return False
        for a in self.axes:
            xa = x[list(a.full_index)]
            if a.X_N_full is not None:
                if not a.X_N_full.contains(xa, tol=1e-9):
                    return False
            elif not self._feasible_lp(a, xa):
                return False
        return True

    def _feasible_lp(self, a: AxisDesign, xa: np.ndarray) -> bool:
        from offboard.control.qp import build_qp

        qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, a.X_bar.hrep(), a.U_bar.hrep(), a.X_f.hrep(), self.N,
                      Z=(a._ZA, a._Zb))
        r = linprog(np.zeros(qp.C.shape[1]), A_ub=qp.C, b_ub=qp.d + qp.E @ xa,
                    bounds=[(None, None)] * qp.C.shape[1], method="highs")
        return bool(r.status == 0)

    def tube_distance(self, x: ArrayLike, x_bar: ArrayLike) -> float:
        """Signed distance-like margin of x - x̄ to Z: max over blocks and facets of a_i.(x - x̄) - b_i (unit
        normals); <= 0 iff x is in the tube x̄ ⊕ Z."""
        z = self.full_state(x) - self.full_state(x_bar)
        return max(a.tube_margin(z[list(a.full_index)]) for a in self.axes)

    # ----------------------------------------------------------------------------------- export
    def to_dict(self, vertices: bool = True) -> dict[str, Any]:
        """The --json object of `offboard design` (sets as {"A", "b", "vertices"}, A x <= b)."""

        def pset(P: Polytope, allow_vertices: bool) -> dict[str, Any]:
            A, b = P.A, P.b
            V = P.vertices.tolist() if (vertices and allow_vertices) else None
            return {"A": A.tolist(), "b": b.tolist(), "vertices": V}

        axes = {}
        for a in self.axes:
            big = a.name == "coupled"
            axes[a.name] = {
                "A": a.A.tolist(), "B": a.B.tolist(), "K": a.K.tolist(), "K_f": a.K_f.tolist(),
                "Q": a.Q.tolist(), "P": a.P.tolist(), "Q_f": a.Q_f.tolist(),
                "u_bar_bound": a.u_bar_bound.tolist(),
                "W": pset(a.W, not big), "X": pset(a.X, True), "U": pset(a.U, True), "Z": pset(a.Z, not big),
                "X_bar": pset(a.X_bar, not big), "U_bar": pset(a.U_bar, True), "X_f": pset(a.X_f, not big),
                "X_N": pset(a.X_N, True) if a.X_N is not None else None,  # X̄_N (nominal, 5.2)
                "X_N_plus_Z": pset(a.X_N_full, True) if a.X_N_full is not None else None,  # X_N = X̄_N ⊕ Z (4.2)
            }
        sc = self.scenario
        out = {"scenario": self.scenario.name, "dt": self.dt, "N": self.N,
               "model": {"kind": sc.axis_model, "tau_s": np.asarray(sc.tau_s).tolist(),
                         "delay_s": np.asarray(sc.delay_s).tolist(),
                         "states": ["p", "v", "a"][:sc.n_axis]},
               "E": (None if sc.e_lower is None or sc.e_upper is None
                     else {"lower": sc.e_lower.tolist(), "upper": sc.e_upper.tolist()})}
        if self.coupled:
            out["coupled"] = axes["coupled"]
        else:
            out["axes"] = axes
        return out
