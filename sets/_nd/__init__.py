"""n-D representation conversions: cdd (double description) and qhull, plus small LP helpers; by job in
merge.py (near-duplicate rows and points), vertices.py (vertex enumeration), facets.py (hulls, facets, minimal
H-representations, volume) and lp.py (LPs: optimum, feasibility, boundedness, redundancy removal).  This module
holds the FAST switch that all of them read, and their names.

Tolerance: facets whose (unit normal, offset) agree within ``REL_TOL * scale`` and vertices closer than
``REL_TOL * scale`` are merged (scale = largest absolute coordinate), the same rule as the 2-D path.
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

from .._planar import REL_TOL, scale_of  # one merge rule for both paths
from .facets import cdd_minimal_h, cdd_v_to_h, hull, normalize_rows, volume
from .lp import is_feasible, lp_bounded, lp_max, lp_minimal
from .merge import _first_of_each_row, close_pairs, merge_close_points, unique_points, unique_rows
from .vertices import ORIGIN_MARGIN, cdd_h_to_v, extreme_points, h_to_v, refine_vertices, tight

__all__ = [
    "FAST", "ORIGIN_MARGIN", "REL_TOL", "_first_of_each_row", "cdd_h_to_v", "cdd_minimal_h", "cdd_v_to_h",
    "close_pairs", "extreme_points", "h_to_v", "hull", "is_feasible", "lp_bounded", "lp_max", "lp_minimal",
    "merge_close_points", "normalize_rows", "reference_path", "refine_vertices", "scale_of", "tight",
    "unique_points", "unique_rows", "volume",
]

FAST = True
"""Vectorised n-D kernels (same results as the reference loops they replace); ``reference_path()``
switches them off, for the tests and the benchmark that compare both."""


@contextlib.contextmanager
def reference_path() -> Iterator[None]:
    """Run the block with the reference (loop and one-LP-per-row) n-D algorithms instead of the fast ones."""
    global FAST
    old, FAST = FAST, False
    try:
        yield
    finally:
        FAST = old
