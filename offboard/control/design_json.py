"""The design as JSON data: the --json object of `offboard design` (TubeDesign.to_dict).

Per block the model, gains and costs, and every set as {"A", "b", "vertices"} (A x <= b, vertices None where
they are not enumerated: the coupled 6-D sets, or vertices=False); the scenario's dt, N, axis model and E.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from sets import Polytope

if TYPE_CHECKING:
    from offboard.control.design import TubeDesign

__all__ = ["design_dict"]


def design_dict(design: TubeDesign, vertices: bool = True) -> dict[str, Any]:
    """The --json object of `offboard design` (sets as {"A", "b", "vertices"}, A x <= b); vertices=False leaves
    the vertex lists out (None)."""

    def pset(P: Polytope, allow_vertices: bool) -> dict[str, Any]:
        A, b = P.A, P.b
        V = P.vertices.tolist() if (vertices and allow_vertices) else None
        return {"A": A.tolist(), "b": b.tolist(), "vertices": V}

    axes = {}
    for a in design.axes:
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
    sc = design.scenario
    out = {"scenario": design.scenario.name, "dt": design.dt, "N": design.N,
           "model": {"kind": sc.axis_model, "tau_s": np.asarray(sc.tau_s).tolist(),
                     "delay_s": np.asarray(sc.delay_s).tolist(),
                     "states": ["p", "v", "a"][:sc.n_axis]},
           "E": (None if sc.e_lower is None or sc.e_upper is None
                 else {"lower": sc.e_lower.tolist(), "upper": sc.e_upper.tolist()})}
    if design.coupled:
        out["coupled"] = axes["coupled"]
    else:
        out["axes"] = axes
    return out
