"""TubeDesign: everything the two tube MPC controllers need, computed once from a scenario (paper 3 to 6).

Per axis (when X, U and W are boxes, as in the paper) or for the coupled 6-D model (general half-spaces):
K (pole placement or LQR), W, Z (rpi_sequence Z_i or mrpi_outer), X̄ = X ⊖ Z (10), Ū = U ⊖ KZ (11), K_f,
Q_f (condition 14), X̄_f = max positively invariant subset of {x̄ ∈ X̄ : K_f x̄ ∈ Ū} under A + BK_f (6.2),
X̄_N (5.2) and X_N = X̄_N ⊕ Z (4.2). All sets are in paper axes RELATIVE TO THE REFERENCE (x - r).

The reference-independent part (K, W, Z, Ū, K_f, Q_f; the coupled model's product Z) is tubes.tube_blocks;
here the sets that move with the reference: X, X̄, X̄_f and X̄_N per block (AxisDesign, axis_design), and
the queries on the full state. The coupled model's X̄, X̄_f and QP are genuinely 6-D; X̄_N is not computed in
6-D (contains_initial_state solves the feasibility LP instead). The refusals (Z ⊄ X, a reference outside
X ⊖ Z, X̄_f not invariant) are design_checks; the --json object is design_json.

Output feedback on the vehicle's estimate (Mayne, Raković, Findeisen and Allgöwer 2006, with their observer
replaced by the vehicle's own estimator, x̂ = y): the controller acts on the estimate x̂, W bounds the one-step
residual of x̂ itself (x̂+ - A x̂ - B u, what a flight log measures), and E ([estimation]) bounds the estimation
error x̂ - x. Then x̂ - x̄ ∈ Z, and the true x ∈ x̄ ⊕ Z ⊕ (-E), so the tightening is X̄ = X ⊖ (Z ⊕ (-E)) and
Ū = U ⊖ KZ (u is computed from x̂ alone). With no [estimation] section E = {0}: the paper's state feedback.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from offboard.control import design_checks
from offboard.control.axis_design import AxisDesign
from offboard.control.design_json import design_dict
from offboard.control.scenario import Scenario, load_scenario
from offboard.control.tubes import TubeBlock, state_constraints, tube_blocks
from offboard.errors import ConfigError
from sets import Polytope, feasible_set, max_positive_invariant

__all__ = ["AxisDesign", "TubeDesign"]


def _hrep(P: Polytope) -> tuple[np.ndarray, np.ndarray]:
    """P.hrep(): (A, b), unit-norm rows, minimal (the frozen benchmarks/baseline_step.py imports this name)."""
    return P.hrep()


def _lp_redundant(A: np.ndarray, b: np.ndarray, j: int, keep: list[int]) -> bool:
    from scipy.optimize import linprog  # here, as in mpc.py: scipy.optimize costs ~0.6 s of an agent's start-up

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


class TubeDesign:
    """K, Z, X̄, Ū, K_f, Q_f, X̄_f, X̄_N for a scenario; see the module docstring.

    design.axes: list of AxisDesign ("x", "y", "z"), or one "coupled" AxisDesign for the 6-D model.
    """

    def __init__(self, scenario: Scenario, reference: ArrayLike | None = None,
                 _static: list[TubeBlock] | None = None) -> None:
        self.scenario = scenario
        self.dt = scenario.dt
        self.N = scenario.N
        self.coupled = scenario.coupled
        self.reference = np.array(scenario.reference if reference is None else reference, float).reshape(3)
        self._static = _static if _static is not None else tube_blocks(scenario)
        if _static is None:
            design_checks.check_Z_in_X(scenario, self._static)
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

    def _build_block(self, st: TubeBlock) -> AxisDesign:
        sc = self.scenario
        tm = dict(st.timings)
        AXh, bXh = state_constraints(sc, st, self.reference)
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

    def _full_index(self, st: TubeBlock) -> tuple[int, ...]:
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

    # ----------------------------------------------------------------------------------- refusals
    def check_reference(self, r: ArrayLike) -> None:
        """Raise ConfigError unless r (3,) with the whole tube around it lies inside X (the shifted constraints);
        see design_checks.check_reference."""
        design_checks.check_reference(self.scenario, self._static, r)

    def require_invariant_terminal_set(self) -> None:
        """Refuse to fly (ConfigError) when X̄_f is not proved invariant; `fly` and `demo` call this before
        anything is armed (design_checks.require_invariant_terminal_set)."""
        design_checks.require_invariant_terminal_set(self.scenario, self.axes)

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
        from scipy.optimize import linprog

        from offboard.control.qp.problem import build_qp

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
        """The --json object of `offboard design` (design_json.design_dict)."""
        return design_dict(self, vertices)
