"""n-D representation conversions: cdd (double description) and qhull, plus small LP helpers; by job in
merge.py (near-duplicate rows and points), vertices.py (vertex enumeration), facets.py (hulls, facets, minimal
H-representations, volume) and lp.py (LPs: optimum, feasibility, boundedness, redundancy removal); switch.py holds
the switch between their vectorised paths and the reference loops (``KERNELS.fast``, ``reference_path()``) that all
of them read.  This module names what they offer.

Tolerance: facets whose (unit normal, offset) agree within ``REL_TOL * scale`` and vertices closer than
``REL_TOL * scale`` are merged (scale = largest absolute coordinate), the same rule as the 2-D path.

Imports: numpy, scipy, cdd and sets._planar (the shared merge rule). Imported by: the rest of sets (polytope.py,
_algebra.py, _convert.py, distance.py, invariance.py), the tests and the set benchmark.
"""
from __future__ import annotations

import contextlib

from .._planar import REL_TOL, scale_of  # one merge rule for both paths
from .facets import cdd_minimal_h, cdd_v_to_h, hull, normalize_rows, volume
from .lp import is_feasible, lp_bounded, lp_max, lp_minimal
from .merge import _first_of_each_row, close_pairs, merge_close_points, unique_points, unique_rows
from .switch import KERNELS
from .vertices import ORIGIN_MARGIN, cdd_h_to_v, extreme_points, h_to_v, refine_vertices, tight

__all__ = [
    "KERNELS", "ORIGIN_MARGIN", "REL_TOL", "_first_of_each_row", "cdd_h_to_v", "cdd_minimal_h", "cdd_v_to_h",
    "close_pairs", "extreme_points", "h_to_v", "hull", "is_feasible", "lp_bounded", "lp_max", "lp_minimal",
    "merge_close_points", "normalize_rows", "reference_path", "refine_vertices", "scale_of", "tight",
    "unique_points", "unique_rows", "volume",
]


def reference_path() -> contextlib.AbstractContextManager[None]:
    """Run the block with the reference (loop and one-LP-per-row) n-D algorithms instead of the fast ones."""
    return KERNELS.reference()
