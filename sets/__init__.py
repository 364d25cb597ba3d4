"""sets: polytopes and invariant sets (pure math: no control, no I/O).

Public API:
    Polytope, hausdorff_distance, rpi_sequence, mrpi_outer, max_positive_invariant, feasible_set,
    is_rpi, is_invariant, template_rpi, default_template  (+ result types ChebyshevBall, MRPIResult, MPIResult,
    FeasibleSetResult, TemplateRPIResult).

Imports: numpy, scipy, pycddlib (cdd), qpsolvers, and matplotlib when a set is drawn; never `sim` or `offboard`.
Imported by: offboard (the tube and terminal-set design), the tests and the benchmarks. The modules: README.md.
"""
from .invariance import (
                         FeasibleSetResult,
                         MPIResult,
                         MRPIResult,
                         feasible_set,
                         is_invariant,
                         is_rpi,
                         max_positive_invariant,
                         mrpi_outer,
                         rpi_sequence,
)
from .polytope import CONTAINS_TOL, REL_TOL, ChebyshevBall, Polytope, distance_to_polytope, hausdorff_distance
from .template import TemplateRPIResult, default_template, template_rpi

__all__ = [
    "Polytope", "hausdorff_distance", "distance_to_polytope", "rpi_sequence", "mrpi_outer",
    "max_positive_invariant", "feasible_set", "is_rpi", "is_invariant", "ChebyshevBall", "MRPIResult",
    "MPIResult", "FeasibleSetResult", "REL_TOL", "CONTAINS_TOL", "template_rpi", "default_template",
    "TemplateRPIResult",
]
