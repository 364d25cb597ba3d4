"""`offboard design`: compute and print the tube MPC design of a scenario (per axis, or the coupled 6-D model)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from offboard.errors import ConfigError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("design", help="compute the tube MPC design (K, Z, X̄, Ū, X̄_f, X̄_N) of a scenario",
                              description="Compute the tube MPC design of a scenario and print it per axis.")
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the paper's scenario)")
    p.add_argument("--k-poles", metavar="A,B", help="eigenvalues of A + BK, e.g. 0.7,0.6 (overrides the scenario)")
    p.add_argument("--kf-poles", metavar="A,B", help="eigenvalues of A + BK_f, e.g. 0.95,0.9 (overrides)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots of the sets of each axis into DIR")
    p.set_defaults(func=run)


def parse_poles(text: str | None, flag: str):
    """'0.7,0.6' -> (0.7, 0.6); ConfigError naming the flag otherwise."""
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{flag}: expected two numbers like 0.7,0.6, got {text!r}") from None
    if len(vals) != 2:
        raise ConfigError(f"{flag}: expected two numbers like 0.7,0.6, got {text!r}")
    if not all(-1 < v < 1 for v in vals) or vals[0] == vals[1]:
        raise ConfigError(f"{flag}: poles must be distinct and inside (-1, 1) (Schur), got {text!r}")
    return vals


def _area(P) -> float:
    try:
        return float(P.volume)
    except Exception:  # 6-D sets: no cheap volume
        return float("nan")


def run(args) -> int:
    from offboard.control.design import TubeDesign

    k = parse_poles(args.k_poles, "--k-poles")
    kf = parse_poles(args.kf_poles, "--kf-poles")
    t0 = time.perf_counter()
    design = TubeDesign.from_scenario(args.scenario, k_poles=k, kf_poles=kf)
    total = time.perf_counter() - t0
    sc = design.scenario
    if not design.contains_initial_state(sc.x0):
        raise ConfigError(f"scenario {sc.source}: [initial] x0: {sc.x0.tolist()} is outside X_N = X̄_N ⊕ Z, the "
                          "feasible set of the controllers; choose x0 inside X_N, or enlarge X_N with K_f poles "
                          "closer to 1 ([feedback] kf_poles) or a longer horizon")
    if args.plot:
        write_plots(design, Path(args.plot))
    if args.json:
        print(json.dumps(design.to_dict()))
        return 0
    print(f"scenario {sc.name} ({sc.source}): dt {sc.dt} s, N {sc.N}, "
          f"{'coupled 6-D model' if design.coupled else 'per-axis 2-D models'}, K poles {sc.k_poles or 'lqr'}, "
          f"K_f poles {sc.kf_poles or 'lqr'}, Z = "
          + (f"Z_{sc.tube_iterations:d} (rpi_sequence)" if sc.tube_method == "rpi_sequence"
             else f"mrpi_outer eps {sc.tube_eps:g}")
          + "; "
          f"designed in {total * 1e3:.0f} ms")
    for a in design.axes:
        tm = a.timings
        print(f"axis {a.name}:")
        print(f"  K = {a.K.round(4).tolist()}   K_f = {a.K_f.round(4).tolist()}   ({tm.get('K', 0) * 1e3:.2f} ms)")
        if a.name == "coupled":
            zs = ", ".join(f"{_area(z):.5g} ({len(z.vertices)} vertices)" for z in a.Z_parts)
            print(f"  Z = Z_x x Z_y x Z_z, per-axis areas {zs}   ({tm.get('Z', 0) * 1e3:.2f} ms)")
        else:
            print(f"  Z: area {_area(a.Z):.5g}, {len(a.Z.vertices)} vertices   ({tm.get('Z', 0) * 1e3:.2f} ms)")
        ub = ", ".join(f"[{lo:.4f}, {hi:.4f}]" for lo, hi in zip(a.u_bar_lower, a.u_bar_upper, strict=True))
        kz = ", ".join(f"[{lo:.4f}, {hi:.4f}]" for lo, hi in zip(a.kz_lower, a.kz_upper, strict=True))
        print(f"  |ū| <= {', '.join(f'{v:.4f}' for v in a.u_bar_bound)} m/s^2   (Ū = {ub}, KZ in {kz})")
        area = f"area {_area(a.X_f):.5g}" if a.name != "coupled" else "6-D"
        print(f"  X̄_f: {len(a.X_f.b)} facets, {area}, {a.mpi_iterations} iterations "
              f"(stopped by {a.mpi_stopped_by}"
              f"{'' if a.X_f_invariant else '; NOT invariant: recursive feasibility is not guaranteed'})"
              f"   ({tm.get('X_f', 0) * 1e3:.2f} ms)")
        if a.X_N is not None:
            print(f"  X̄_N: area {_area(a.X_N):.5g}, {len(a.X_N.b)} facets   ({tm.get('X_N', 0) * 1e3:.2f} ms)")
        else:
            print("  X̄_N: not computed for the 6-D model (membership is checked by an LP)")
    print(f"x0 = {sc.x0.tolist()} is in X_N = X̄_N ⊕ Z")
    return 0


def write_plots(design, out: Path) -> None:
    """One PNG per axis with W, Z, X̄, X̄_f and X̄_N in the (p, v) plane."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--plot: cannot create {out} ({exc.strerror}); give a writable directory") from None
    from offboard.control.axis_design import pv_plane

    for a in design.axes:
        if a.name == "coupled":
            continue
        fig, axs = plt.subplots(1, 3, figsize=(13, 4))
        pv_plane(a.W_pv if a.W_pv is not None else a.W).plot(axs[0], color="tab:gray")
        axs[0].set_title(f"W (axis {a.name})")
        pv_plane(a.Z).plot(axs[1], color="tab:red")
        axs[1].set_title("Z" + (" (projected on p, v)" if a.Z.dim == 3 else ""))
        for P, c, lab in ((a.X_bar, "lightgray", "X̄"), (a.X_N, "tab:blue", "X̄_N"), (a.X_f, "tab:green", "X̄_f")):
            pv_plane(P).plot(axs[2], color=c, label=lab)
        axs[2].legend()
        axs[2].set_title("X̄, X̄_N, X̄_f")
        for ax in axs:
            ax.set_xlabel(f"p_{a.name} [m]")
            ax.set_ylabel(f"v_{a.name} [m/s]")
        fig.tight_layout()
        fig.savefig(out / f"design_{a.name}.png", dpi=100)
        plt.close(fig)
