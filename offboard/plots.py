"""PNG plots of a flight from its steps.csv (matplotlib, Agg backend; no display needed).

positions.png: p_x, p_y, p_z (paper axes, relative to the reference) against vehicle time, with the nominal
x_bar, the tube x_bar (+) Z (its extent on each position axis) and the state constraints X.
inputs.png:    u, u_bar and K (x - x_bar) per axis, with the input constraints U.
phase_y.png:   the wall axis' phase plane (p_y, v_y): x, x_bar and tube cross-sections, as in the paper's Fig. 5.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")



def _save(fig, path):
    """Lay out, write (110 dpi) and close one figure; returns its path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

def tube_extent(design) -> np.ndarray | None:
    """Extent of Z on each state (support along +e_i, and minus the support along -e_i), shape (2, 6)
    [upper, lower], from design.axes (per-axis 2-D Z or the coupled 6-D Z); None when unavailable."""
    axes = getattr(design, "axes", None)
    if not axes:
        return None
    ext = np.zeros((2, 6))
    try:
        for a in axes:
            idx = list(a.state_index)
            E = np.eye(len(idx))
            ext[0, idx] = a.Z_support(E)
            ext[1, idx] = -a.Z_support(-E)
    except Exception:
        return None
    return ext


def _z_projection(design, dims=(2, 3)):
    """Vertices of Z projected on the state dimensions ``dims`` (for the phase plot), or None. An axis's Z may
    have more coordinates than its state_index names (a lag axis: p, v and the lagged acceleration a): the
    projection keeps the named ones."""
    for a in getattr(design, "axes", None) or []:
        idx = list(a.state_index)
        if all(d in idx for d in dims):
            try:
                coords = [idx.index(d) for d in dims]
                Z = a.Z if a.Z.dim == len(coords) and coords == list(range(len(coords))) else a.Z.project(coords)
                return np.asarray(Z.vertices)
            except Exception:
                return None
    return None


def _hull_order(V: np.ndarray) -> np.ndarray:
    c = V.mean(axis=0)
    return V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]


def plot_flight(out_dir, design=None, report=None, frame=None, steps_csv=None, scenario=None) -> list[Path]:
    """Write positions.png, inputs.png and phase_y.png into ``out_dir`` from its steps.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offboard.logs import read_steps

    out_dir = Path(out_dir)
    d = read_steps(steps_csv or out_dir / "steps.csv")
    if len(d["time_boot_ms"]) == 0:
        return []
    sc = scenario if scenario is not None else getattr(design, "scenario", None)
    t = (d["time_boot_ms"] - d["time_boot_ms"][0]) / 1000.0
    x, xb, u, ub, kdx, ref = d["x"], d["x_bar"], d["u"], d["u_bar"], d["K_dx"], d["ref"]
    ext = tube_extent(design) if design is not None else None
    paths = []
    names = ("x", "y", "z")

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axes):
        k = 2 * i
        ax.plot(t, x[:, k], label=f"p_{names[i]} (vehicle)", color="C0")
        ax.plot(t, xb[:, k], "--", label="nominal x̄", color="C1")
        if ext is not None:
            ax.fill_between(t, xb[:, k] + ext[1, k], xb[:, k] + ext[0, k], color="C1", alpha=0.2, label="x̄ ⊕ Z")
        if sc is not None:
            ax.plot(t, sc.x_lower[k] - ref[:, i], "k:", lw=1, label="X")
            ax.plot(t, sc.x_upper[k] - ref[:, i], "k:", lw=1)
        ax.set_ylabel(f"p_{names[i]} [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Position relative to the reference (paper axes, z up)")
    axes[-1].set_xlabel("vehicle time since the tube phase started [s]")
    paths.append(_save(fig, out_dir / "positions.png"))

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axes):
        ax.step(t, u[:, i], where="post", label=f"u_{names[i]} = ū + K(x − x̄)", color="C0")
        ax.step(t, ub[:, i], where="post", ls="--", label="ū", color="C1")
        ax.step(t, kdx[:, i], where="post", ls="-.", label="K(x − x̄)", color="C2")
        if sc is not None:
            ax.axhline(sc.u_lower[i], color="k", ls=":", lw=1)
            ax.axhline(sc.u_upper[i], color="k", ls=":", lw=1, label="U")
        ax.set_ylabel(f"u_{names[i]} [m/s²]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Inputs (paper axes, z up)")
    axes[-1].set_xlabel("vehicle time since the tube phase started [s]")
    paths.append(_save(fig, out_dir / "inputs.png"))

    fig, ax = plt.subplots(figsize=(6, 5))
    V = _z_projection(design, (2, 3)) if design is not None else None
    if V is not None and len(V) >= 3:
        V = _hull_order(np.asarray(V))
        for j in range(0, len(t), max(1, len(t) // 15)):
            poly = V + xb[j, 2:4]
            ax.fill(poly[:, 0], poly[:, 1], color="C1", alpha=0.12, lw=0.5, ec="C1")
    ax.plot(x[:, 2], x[:, 3], ".-", ms=3, label="x (vehicle)")
    ax.plot(xb[:, 2], xb[:, 3], "--", label="x̄ (nominal)")
    if sc is not None:
        ax.axvline(sc.x_lower[2] - ref[0, 1], color="k", ls=":", lw=1, label="X (wall side)")
    ax.set_xlabel("p_y [m]")
    ax.set_ylabel("v_y [m/s]")
    ax.set_title("Wall axis phase plane with tube cross-sections x̄ ⊕ Z")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir / "phase_y.png"))
    return paths
