"""Drawing a 1-D or 2-D polytope on a matplotlib axis (the one place sets meets matplotlib, imported when called)."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .polytope import Polytope


def plot(P: Polytope, ax: Any = None, **kwargs: Any) -> Any:
    """Draw P (2-D: filled, 1-D: an interval on the x axis) on ax (default: the current axis); the artist."""
    if P._n not in (1, 2):
        raise ValueError(f"plot draws 1-D or 2-D polytopes; project this {P._n}-D one first")
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.gca()
    V = P._need_vertices("plot")
    if len(V) == 0:
        return None
    if P._n == 1:
        (line,) = ax.plot([V.min(), V.max()], [0.0, 0.0], **kwargs)
        return line
    kwargs.setdefault("alpha", 0.4)
    if len(V) < 3:
        (line,) = ax.plot(V[:, 0], V[:, 1], **kwargs)
        return line
    (patch,) = ax.fill(V[:, 0], V[:, 1], **kwargs)
    return patch
