"""The condensed parametric QPs of the two controllers and their solvers, one module per backend (as qpsolvers).

    problem.py    ParametricQP (P_N of 4.1 and P̌_N of 4.2, built once), QPBackend, Solution, make_solver
    daqp.py       DaqpBackend, the default: a dual active-set solver that also gives the optimal active set
    proxsuite.py  ProxsuiteBackend
    qpsolvers.py  QpsolversBackend: any other qpsolvers backend (clarabel, osqp, highs, scs, cvxopt)

May import: numpy, the solver packages (each backend only its own, loaded when chosen).
Imported by: offboard.control (mpc, tube_controller, step_maps, prediction, design), benchmarks.
"""

from offboard.control.qp.problem import (
    CHECK_TOL,
    DEFAULT_SOLVER,
    FEAS_TOL,
    SOLVERS,
    AffineMap,
    Array,
    HRep,
    ParametricQP,
    QPBackend,
    Solution,
    StepStatus,
    build_qp,
    make_solver,
    prediction_matrices,
)

__all__ = ["CHECK_TOL", "DEFAULT_SOLVER", "FEAS_TOL", "SOLVERS", "AffineMap", "Array", "HRep", "ParametricQP",
           "QPBackend", "Solution", "StepStatus", "build_qp", "make_solver", "prediction_matrices"]
