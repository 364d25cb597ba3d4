"""AxisDesign: the finished design of one block (an axis "x" | "y" | "z", or the coupled 6-D model).

The model (A, B), the gains K and K_f, the costs Q, P, Q_f and every set of the paper for the block: W, X, U,
Z, X̄ = X ⊖ Z, Ū = U ⊖ KZ, X̄_f, X̄_N and X_N = X̄_N ⊕ Z, relative to the reference; and the block's cheap
queries on Z (facet margin, gauge). TubeDesign (design) builds one per block.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sets import Polytope

__all__ = ["AxisDesign", "SupportFn"]

SupportFn = Callable[[np.ndarray], np.ndarray]  # directions (k, n) -> support values (k,)


def pv_plane(P: Polytope) -> Polytope:
    """A set of one axis in its (p, v) plane: itself for the double integrator, its projection for a lag axis
    (p, v, a), whose a is the controller's own state."""
    return P if P.dim == 2 else P.project([0, 1])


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
