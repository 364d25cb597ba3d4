"""The checks that refuse a design, a reference or a flight, each with a message naming the set that fails, by how
much, and what to change in the scenario (ConfigError).

check_Z_in_X: Z ⊂ X, needed for a nonempty X̄ = X ⊖ Z (section 3). check_reference: the reference with the
whole tube around it inside X. require_invariant_terminal_set: X̄_f proved invariant (recursive feasibility),
before `fly` or `demo` arms anything.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from offboard.control.axis_design import AxisDesign
from offboard.control.model import AXES
from offboard.control.scenario import Scenario
from offboard.control.tubes import TubeBlock, state_constraints
from offboard.errors import ConfigError

__all__ = ["check_Z_in_X", "check_reference", "require_invariant_terminal_set"]


def _pad(v: np.ndarray, n: int) -> np.ndarray:
    """v (p, v) padded with zeros to n states (the lag state of a reference is 0)."""
    return np.concatenate([v, np.zeros(n - len(v))]) if len(v) < n else v


def check_Z_in_X(sc: Scenario, blocks: list[TubeBlock]) -> None:
    """The remark of section 3: Z ⊂ X (in its interior) is needed for a nonempty X̄ = X ⊖ Z."""
    for st in blocks:
        A, b = state_constraints(sc, st, np.zeros(3))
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

def check_reference(sc: Scenario, blocks: list[TubeBlock], r: ArrayLike) -> None:
    """Raise ConfigError unless the state r_s = (r_x, 0, r_y, 0, r_z, 0) lies inside X ⊖ Z (the shifted
    constraints must contain the reference with the whole tube around it)."""
    r = np.asarray(r, float).reshape(-1)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise ConfigError(f"reference: must be 3 finite numbers (paper axes x, y, z up), got {r.tolist()}")
    r6 = np.zeros(6)
    r6[[0, 2, 4]] = r
    for st in blocks:
        A, b = state_constraints(sc, st, np.zeros(3))
        margin = b - st.tight_support(A) - A @ _pad(r6[list(st.sx)], A.shape[1])
        if np.any(margin <= 1e-9):
            j = int(np.argmin(margin))
            if st.name == "coupled" or j >= 2 * len(st.sx):
                what = f"violates constraint row {j} of X ⊖ Z by {-margin[j]:.3f}"
            else:
                what = _axis_range_text(st, A, b)
            raise ConfigError(f"reference: {tuple(round(float(v), 4) for v in r)} is outside the state "
                              f"constraints shrunk by the tube (X ⊖ Z) on {st.name}: {what}; choose a "
                              "reference inside")

def _axis_range_text(st: TubeBlock, A: np.ndarray, b: np.ndarray) -> str:
    hz = st.tight_support(A)
    parts = []
    for k, i in enumerate(st.sx):
        if i % 2 == 0:
            lo, hi = -(b[len(st.sx) + k] - hz[len(st.sx) + k]), b[k] - hz[k]
            parts.append(f"p_{AXES[i // 2]} must be in ({lo:.3f}, {hi:.3f}) m")
    return ", ".join(parts)

def require_invariant_terminal_set(sc: Scenario, axes: list[AxisDesign]) -> None:
    """Refuse to fly (ConfigError) a design whose X̄_f the MPI iteration did not prove invariant (stopped
    by [terminal] max_iter, or early by the Hausdorff rule): recursive feasibility, the tube MPC's
    guarantee, then does not hold. `fly` and `demo` call this before anything is armed."""
    bad = [a for a in axes if not a.X_f_invariant]
    if not bad:
        return
    a = bad[0]
    raise ConfigError(
        f"scenario {sc.source}: [terminal]: X̄_f is not invariant on axis {', '.join(b.name for b in bad)} (the "
        f"iteration stopped by {a.mpi_stopped_by} after {a.mpi_iterations} of max_iter = {sc.terminal_max_iter}"
        f", rule = {sc.terminal_rule!r}), so recursive feasibility is not guaranteed; refusing to fly: raise "
        "[terminal] max_iter (e.g. 200) or use rule = \"exact\"")
