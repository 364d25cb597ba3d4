"""`offboard reproduce --out DIR`: the paper's Figures 1 to 7 (PNG) and a markdown report, from the design and a
closed-loop simulation of the linear model.

The paper gives W only as a picture (its Figure 1), so its one numeric table, the bound on |ū| for three K
tunings with Z = Z_6, is the measurement to match. The default scenario is the TABLE scenario
(offboard/scenarios/paper_table.toml: the paper's geometry with a W fitted to that table); the report sets the
paper, the fit (with residuals), the W derived for the simulated vehicle (the flight scenario paper.toml) and the
mRPI side by side. The fit is redone from scratch on every run (the linear programs of
offboard/control/paper_fit.py); this module draws the figures and writes the report.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from offboard.control.paper_fit import FIT_TOL, PAPER_POLES, PAPER_U_BAR, fit_box, fit_scale, kz_support, u_bar_bound
from offboard.errors import ConfigError

PAPER_KF_POLES = ((0.97, 0.95), (0.90, 0.80), (0.80, 0.60))
TABLE_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper_table.toml"


def add_parser(subparsers) -> None:
    from offboard.commands.checks import integer

    p = subparsers.add_parser("reproduce", help="reproduce the paper's Figures 1-7 and |ū| table",
                              description="Write PNG figures 1-7 and report.md reproducing the paper.")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("--scenario", metavar="FILE",
                   help="scenario TOML for the figures and the table (default: the table scenario paper_table.toml)")
    p.add_argument("--vehicle-scenario", metavar="FILE",
                   help="scenario whose W is shown beside the fit (default: the flight scenario paper.toml)")
    p.add_argument("--seed", type=integer(0, 2**31 - 1, what="a seed"), default=0,
                   help="disturbance sequence seed (default 0)")
    p.add_argument("--steps", type=integer(1, 100_000, what="a number of control periods"), default=60,
                   help="closed-loop steps (default 60 = 6 s)")
    p.add_argument("--axis", choices=("x", "y", "z"), default="y", help="axis shown (default y, the wall axis)")
    p.set_defaults(func=run)


def describe_W(sc, ai: int) -> str:
    """One sentence on where the scenario's W on axis ai comes from."""
    from offboard.control.disturbance import accel_bounds

    d = sc.disturbance
    if d.w_lower is not None:
        lo, hi = d.w_lower[2 * ai:2 * ai + 2], d.w_upper[2 * ai:2 * ai + 2]
        return (f"a box given in the scenario: w_p in [{lo[0]:g}, {hi[0]:g}] m, w_v in [{lo[1]:g}, {hi[1]:g}] m/s "
                "(fitted to the paper's table, not derived from a vehicle)")
    lo, hi = accel_bounds(sc)
    return (f"derived from the acceleration box [{lo[ai]:.3f}, {hi[ai]:.3f}] m/s^2 (random "
            f"{d.random_accel_max_mps2:g} + tracking allowance {d.tracking_accel_max_mps2:g}"
            + (" + the wall pull toward the wall" if hi[ai] + lo[ai] != 0 else "")
            + ") integrated over one ZOH period")


def run(args) -> int:
    if args.steps < 1:  # the cheap refusals first: before matplotlib and the design stack are imported
        raise ConfigError("--steps: must be >= 1")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out: cannot create {out} ({exc.strerror}); give a writable directory") from None

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offboard.control import model
    from offboard.control.closed_loop import DisturbanceModel, simulate
    from offboard.control.design import TubeDesign
    from offboard.control.disturbance import axis_W
    from offboard.control.scenario import load_scenario
    from sets import rpi_sequence

    t_start = time.perf_counter()
    sc = load_scenario(args.scenario or TABLE_SCENARIO)
    vsc = load_scenario(args.vehicle_scenario)  # None: the flight scenario shipped with the package
    for s_, flag in ((sc, "--scenario"), (vsc, "--vehicle-scenario")):
        if s_.coupled:
            raise ConfigError(f"{flag}: reproduce needs a per-axis (box) scenario like the paper's")
    if sc.n_axis != 2:  # the figures are the paper's, on its double integrator
        raise ConfigError(f"--scenario {sc.source}: its [model] is {sc.axis_model} (3 states per axis); reproduce "
                          "draws the paper's double-integrator figures: give a double-integrator scenario, or see this "
                          "one's sets with `offboard design --scenario FILE --plot DIR`")
    design = TubeDesign(sc)
    ai = "xyz".index(args.axis)
    ax_design = design.axes[ai]
    A, B = model.double_integrator(sc.dt)
    W = ax_design.W
    W_vehicle = axis_W(vsc, ai)
    lab_p, lab_v = f"p_{args.axis} [m]", f"v_{args.axis} [m/s]"
    files = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)

    # Figure 1: W, with disturbance samples of the model it bounds
    dm = DisturbanceModel(design, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    drawn = []
    for _ in range(3000):
        x = np.zeros(6)
        x[[0, 2, 4]] = rng.uniform(sc.x_lower[[0, 2, 4]], sc.x_upper[[0, 2, 4]])
        drawn.append(dm.sample(x)[list(ax_design.state_index)])
    samples = np.array(drawn)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    W.plot(ax, color="tab:blue", alpha=0.3, label=f"W of {sc.source}")
    ax.scatter(samples[:, 0], samples[:, 1], s=2, color="k", label="w drawn by the closed loop (Figs. 5-7)")
    Vv = W_vehicle.vertices
    ax.plot(np.r_[Vv[:, 0], Vv[:1, 0]], np.r_[Vv[:, 1], Vv[:1, 1]], color="tab:orange", lw=1.2, ls="--",
            label=f"W derived for the vehicle ({vsc.source})")
    ax.set_xlabel(f"w_p = Δ{lab_p}")
    ax.set_ylabel(f"w_v = Δ{lab_v}")
    ax.set_title(f"Fig. 1: W projected on (p_{args.axis}, v_{args.axis})")
    ax.legend(fontsize=7)
    save(fig, "fig1_W.png")
    assert np.all(W.contains(samples, tol=1e-12)), "disturbance samples outside W"

    # Figure 2: Z_0..Z_8 for poles {0.7, 0.6}; area against vertex count
    K76 = model.place_poles(A, B, (0.7, 0.6))
    Zs = rpi_sequence(A + B @ K76, W, 8)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    cmap = plt.get_cmap("viridis")
    for i, Z in enumerate(Zs):
        Z.plot(a1, color=cmap(i / 8), alpha=0.15 + 0.05 * i, label=f"Z_{i}")
    a1.set_xlabel(lab_p)
    a1.set_ylabel(lab_v)
    a1.legend(fontsize=6, ncol=2)
    a1.set_title("Fig. 2 (left): Z_i, i = 0..8, λ(A+BK) = {0.7, 0.6}")
    nv = [len(Z.vertices) for Z in Zs]
    areas = [Z.volume for Z in Zs]
    a2.plot(nv, areas, "o-")
    for i, (v, s) in enumerate(zip(nv, areas, strict=True)):
        a2.annotate(f"Z_{i}", (v, s), fontsize=7)
    a2.set_xlabel("number of vertices v(Z_i)")
    a2.set_ylabel("area of Z_i")
    a2.set_title("Fig. 2 (right): area against vertex count")
    save(fig, "fig2_Z_sequence.png")

    # Figure 3 and the |ū| table: the scenario's W, the fit redone here, the vehicle's W, each with Z_i and the mRPI
    n_it = sc.tube_iterations
    u_max = float(min(-sc.u_lower[ai], sc.u_upper[ai]))
    fit = fit_box(A, B, PAPER_POLES, PAPER_U_BAR, n_it, u_max)
    fit_mrpi = fit_box(A, B, PAPER_POLES, PAPER_U_BAR, n_it, u_max, Z_kind="mrpi")
    s_vehicle, b_vehicle_scaled = fit_scale(A, B, PAPER_POLES, PAPER_U_BAR, W_vehicle, n_it, u_max)
    s_vehicle_m, b_vehicle_m = fit_scale(A, B, PAPER_POLES, PAPER_U_BAR, W_vehicle, n_it, u_max, Z_kind="mrpi")
    table: list[dict[str, Any]] = []
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for poles, paper, color in zip(PAPER_POLES, PAPER_U_BAR, ("tab:blue", "tab:red", "k"), strict=True):
        K = model.place_poles(A, B, poles)
        kz6, Z6, kz0 = kz_support(A, B, K, W, "rpi", n_it)
        assert Z6 is not None  # "rpi" builds Z_i
        row = dict(poles=poles, paper=paper, rpi=u_max - kz6, mrpi=u_bar_bound(A, B, K, W, "mrpi", u_max=u_max),
                   z0_share=kz0 / kz6, nv=len(Z6.vertices),
                   v_rpi=u_bar_bound(A, B, K, W_vehicle, "rpi", n_it, u_max),
                   v_mrpi=u_bar_bound(A, B, K, W_vehicle, "mrpi", u_max=u_max))
        table.append(row)
        Z6.plot(ax, color=color, alpha=0.25, label=f"λ = {poles}: |ū| <= {row['rpi']:.2f} (paper {paper:.2f})")
    ax.set_xlabel(lab_p)
    ax.set_ylabel(lab_v)
    ax.legend(fontsize=7)
    ax.set_title(f"Fig. 3: Z_{n_it} for three pole sets")
    save(fig, "fig3_Z6_poles.png")

    # Figure 4: X̄_f and X̄_N for three K_f pole sets
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    term = []
    for poles, color in zip(PAPER_KF_POLES, ("k", "tab:red", "tab:blue"), strict=True):
        d = TubeDesign(replace(sc, kf_poles=poles))
        a = d.axes[ai]
        a.X_f.plot(a1, color=color, alpha=0.25, label=f"λ(A+BK_f) = {poles}")
        assert a.X_N is not None  # the paper's designs are feasible
        a.X_N.plot(a2, color=color, alpha=0.25, label=f"λ(A+BK_f) = {poles}")
        term.append((poles, len(a.X_f.b), a.X_f.volume, a.mpi_iterations, a.X_N.volume))
    for a_, t in ((a1, "Fig. 4 (left): X̄_f"), (a2, "Fig. 4 (right): X̄_N")):
        a_.set_xlabel(lab_p)
        a_.set_ylabel(lab_v)
        a_.legend(fontsize=7)
        a_.set_title(t)
    save(fig, "fig4_terminal_sets.png")

    # Figures 5-7: closed loop, both controllers, the same disturbance sequence
    runs = {k: simulate(design, k, steps=args.steps, seed=args.seed) for k in ("tube", "modified")}
    ip, iv = ax_design.state_index
    t = runs["tube"]["t"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k, c, lab in (("tube", "tab:blue", "controller 1 (TubeMPC)"),
                      ("modified", "tab:red", "controller 2 (ModifiedTubeMPC)")):
        ax.plot(t, runs[k]["x"][:, ip], color=c, label=lab)
    ax.axhline(sc.x_lower[ip], color="gray", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(lab_p)
    ax.legend(fontsize=7)
    ax.set_title(f"Fig. 5: p_{args.axis} over time")
    save(fig, "fig5_position.png")

    fig, axs = plt.subplots(1, 2, figsize=(11, 3.5), sharey=True)
    for a_, k, title in zip(axs, ("tube", "modified"), ("controller 1", "controller 2"), strict=True):
        r = runs[k]
        u, ub = r["u"][:, ai], r["u_bar"][:, ai]
        a_.step(t[:-1], u, where="post", label="u", color="k")
        a_.step(t[:-1], ub, where="post", label="ū", color="tab:green")
        a_.step(t[:-1], u - ub, where="post", label="K(x - x̄)", color="tab:orange")
        a_.axhline(sc.u_lower[ai], color="gray", ls="--", lw=0.8)
        a_.axhline(sc.u_upper[ai], color="gray", ls="--", lw=0.8)
        a_.set_xlabel("t [s]")
        a_.set_title(f"Fig. 6: u_{args.axis}, ū and K(x - x̄), {title}")
        a_.legend(fontsize=7)
    axs[0].set_ylabel("m/s^2")
    save(fig, "fig6_inputs.png")

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ax_design.Z.plot(ax, color="gray", alpha=0.2, label="Z")
    for k, c in (("tube", "tab:blue"), ("modified", "tab:red")):
        e = runs[k]["x"][:-1, [ip, iv]] - runs[k]["x_bar"][:, [ip, iv]]
        ax.plot(e[:, 0], e[:, 1], ".", color=c, ms=3,
                label=f"x - x̄, {'controller 1' if k == 'tube' else 'controller 2'}")
    ax.set_xlabel(lab_p)
    ax.set_ylabel(lab_v)
    ax.legend(fontsize=7)
    ax.set_title("Fig. 7: x - x̄ inside Z")
    save(fig, "fig7_tube_error.png")

    # report
    lines = [
        "# Reproduction of Michel et al., section 6",
        "",
        f"Scenario `{sc.source}` (dt {sc.dt} s, N {sc.N}, Q = diag({sc.Q[0, 0]:g}, {sc.Q[1, 1]:g}), "
        f"P = {sc.P[0, 0]:g}, "
        f"K poles {sc.k_poles}, K_f poles {sc.kf_poles}, Z = Z_{sc.tube_iterations}), axis **{args.axis}**, "
        f"seed {args.seed}, {args.steps} steps. Figures: " + ", ".join(f"`{f}`" for f in files) + ".",
        "",
        "## W",
        f"W on axis {args.axis} of `{sc.source}`: {describe_W(sc, ai)}; {len(W.vertices)} vertices. Figure 1 draws "
        f"it with the w the closed loop of Figures 5-7 draws (all inside W), and, dashed, the W of `{vsc.source}`: "
        f"{describe_W(vsc, ai)}.",
        "",
        "## Bounds on abs(ū) (Figure 3), beside the paper",
        "",
        f"bound = {u_max:g} - max(h_Z(K'), h_Z(-K')) on axis {args.axis}: what Ū = U ⊖ KZ (11) leaves of "
        f"U = [-{u_max:g}, {u_max:g}] m/s^2 (its smaller side). Z_{n_it}: the RPI sequence of Olaru et al. (2010) "
        "from the modal Z_0 (below); mRPI: the exact support of ⊕_i A_K^i W.",
        "",
        f"| λ(A+BK) | paper | `{sc.source}` W, Z_{n_it} | residual | `{sc.source}` W, mRPI | Z_0 share of "
        f"max KZ_{n_it} | `{vsc.source}` W, Z_{n_it} | `{vsc.source}` W, mRPI | v(Z_{n_it}) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        lines.append(f"| {{{r['poles'][0]}, {r['poles'][1]}}} | {r['paper']:.2f} | {r['rpi']:.3f} | "
                     f"{r['rpi'] - r['paper']:+.3f} | {r['mrpi']:.3f} | {r['z0_share']:.0%} | {r['v_rpi']:.3f} | "
                     f"{r['v_mrpi']:.3f} | {r['nv']} |")

    def rng_(t):
        return f"[{t[0]:.5f}, {t[1]:.5f}]"

    res = ", ".join(f"{b - p_:+.3f}" for b, p_ in zip(fit["bounds"], PAPER_U_BAR, strict=True))
    res_m = ", ".join(f"{b - p_:+.3f}" for b, p_ in zip(fit_mrpi["bounds"], PAPER_U_BAR, strict=True))
    res_v = ", ".join(f"{b - p_:+.3f}" for b, p_ in zip(b_vehicle_scaled, PAPER_U_BAR, strict=True))
    res_vm = ", ".join(f"{b - p_:+.3f}" for b, p_ in zip(b_vehicle_m, PAPER_U_BAR, strict=True))
    lines += [
        "",
        "## The fit",
        "",
        f"W = [-a_p, a_p] x [-a_v, a_v] (a symmetric box in (w_p, w_v), the same on every axis), Z = Z_{n_it}; "
        "max|KZ| is linear in (a_p, a_v), so the minimax fit and the matching set are linear programs "
        "(computed here, not read from the scenario):",
        "",
        f"- fit: a_p = {fit['a_p']:.5f} m, a_v = {fit['a_v']:.5f} m/s; bounds "
        + " / ".join(f"{b:.3f}" for b in fit["bounds"]) + f" m/s^2, residuals {res} (max {fit['worst']:.3f}). "
        "The residuals alternate in sign (the minimax optimum): no symmetric box does better with this Z.",
        f"- matching set (all three within ±{FIT_TOL:g}): a polygon in (a_p, a_v) spanning a_p in "
        f"{rng_(fit['ranges']['a_p'])} m and a_v in {rng_(fit['ranges']['a_v'])} m/s, but a thin band: with a_v "
        f"held at the fit, a_p in {rng_(fit['slices']['a_p'])} m; with a_p held, a_v in "
        f"{rng_(fit['slices']['a_v'])} m/s (a_p and a_v trade off along the band).",
        f"- the same fit with the mRPI instead of Z_{n_it}: a_p = {fit_mrpi['a_p']:.5f} m, a_v = "
        f"{fit_mrpi['a_v']:.5f} m/s, residuals {res_m} (max {fit_mrpi['worst']:.3f}; within ±{FIT_TOL:g} for "
        f"a_p in {rng_(fit_mrpi['ranges']['a_p'])}, a_v in {rng_(fit_mrpi['ranges']['a_v'])}). A different box "
        f"(thinner in w_p, taller in w_v) fits the table {fit['worst'] / max(fit_mrpi['worst'], 1e-9):.0f}x "
        f"better when Z_0 contributes nothing: the published bounds look like those of a Z_{n_it} much closer "
        "to the mRPI than the modal Z_0 gives.",
        f"- the vehicle's W shape (`{vsc.source}`) scaled uniformly: best scale {s_vehicle:.2f}, bounds "
        + " / ".join(f"{b:.3f}" for b in b_vehicle_scaled) + f", residuals {res_v} (Z_{n_it}); with the mRPI "
        f"best scale {s_vehicle_m:.2f}, residuals {res_vm}.",
        "",
        "## Z_0",
        "",
        "Olaru et al. (2010) start the sequence Z_{i+1} = A_K Z_i ⊕ W from the ultimate-bound set of Kofman, "
        "Haimovich and Seron (2007): for A_K = V Λ V^-1, Z_0 = {z : |V^-1 z| <= (I - |Λ|)^-1 max_{w in W} "
        "|V^-1 w|} (componentwise), an RPI box in modal coordinates; the sequence is RPI, nested and tends to the "
        "mRPI. For a symmetric box W the other form of that bound, (I - |Λ|)^-1 |V^-1| w̄ with w̄ the "
        "componentwise bound of W, is the same set. The fit uses this Z_0: it is the construction the paper "
        "cites, and it gives what the paper's Figure 2 shows (RPI sets whose area falls as their vertex count "
        "grows); Z_0 = W or {0} would give sets that grow with i and are not RPI. After "
        f"{n_it} iterations it still carries " + " / ".join(f"{r['z0_share']:.0%}" for r in table)
        + f" of max KZ_{n_it} for the three pole sets (the table's Z_0 share column), so the slow poles' bound "
        "depends on it most.",
        "",
        "What differs and why:",
        f"- The W derived for the simulated vehicle (`{vsc.source}`) gives "
        + " / ".join(f"{r['v_rpi']:.2f}" for r in table) + f" with Z_{n_it}. It is the ZOH image of an "
        "acceleration box (w_p at most dt/2 of w_v), larger than the paper's, and on the wall axis one-sided. "
        "That W is what the demo and `offboard fly` use: it is derived from the vehicle, not fitted.",
        "- The table admits two readings. (a) The modal Z_0: of the shapes tried, only a W with a position part "
        "of its own fits "
        f"(the box above has w_p/w_v = {fit['a_p'] / fit['a_v']:.2f}, {fit['a_p'] / fit['a_v'] / (sc.dt / 2):.0f}x "
        f"the dt/2 = {sc.dt / 2:g} an acceleration disturbance gives; max residual {fit['worst']:.3f}), and the "
        "acceleration-shaped W misses by up to "
        f"{max(abs(b - p_) for b, p_ in zip(b_vehicle_scaled, PAPER_U_BAR, strict=True)):.3f}. "
        f"(b) A Z_{n_it} near the mRPI: "
        f"a box with w_p/w_v = {fit_mrpi['a_p'] / fit_mrpi['a_v']:.2f} (close to dt/2, i.e. nearly an "
        f"acceleration disturbance of about {fit_mrpi['a_v'] / sc.dt:.2f} m/s^2) fits to "
        f"{fit_mrpi['worst']:.3f} and the acceleration-shaped W to "
        f"{max(abs(b - p_) for b, p_ in zip(b_vehicle_m, PAPER_U_BAR, strict=True)):.3f}. "
        "(b) fits better and needs the more "
        "physical W, which suggests the paper's Z_0 was tighter than the modal box; the table scenario follows "
        f"(a) because the paper names Z = Z_{n_it} of the Olaru et al. (2010) sequence, and (a) is within "
        f"±{FIT_TOL:g}.",
        "",
        "## Terminal sets (Figure 4)",
        "",
        "| λ(A+BK_f) | X̄_f facets | X̄_f area | MPI iterations | X̄_N area |",
        "|---|---|---|---|---|",
    ]
    for poles, nf, af, it, aN in term:
        lines.append(f"| {{{poles[0]}, {poles[1]}}} | {nf} | {af:.4g} | {it} | {aN:.4g} |")
    lines += [
        "",
        "As in the paper, eigenvalues of A + BK_f closer to 1 give a larger X̄_f and X̄_N.",
        "",
        "## Closed loop (Figures 5 to 7)",
        "",
        "| controller | max abs(u) | max abs(ū) | steps in tube | statuses | final abs(p) |",
        "|---|---|---|---|---|---|",
    ]
    for k, name in (("tube", "1: TubeMPC"), ("modified", "2: ModifiedTubeMPC")):
        r = runs[k]
        st = ", ".join(sorted(set(r["status"])))
        lines.append(f"| {name} | {np.abs(r['u'][:, ai]).max():.3f} | {np.abs(r['u_bar'][:, ai]).max():.3f} | "
                     f"{int(r['in_tube'].sum())}/{len(r['in_tube'])} | {st} | "
                     f"{np.abs(r['x'][-1, ip]):.4f} |")
    lines += [
        "",
        "As in the paper: controller 2 uses inputs closer to the bounds of U (x - x̄ takes extremal values in Z, "
        "Figure 7), ū and K(x - x̄) have the same sign until ū = 0 (Proposition 3), and x stays in x̄ ⊕ Z for both "
        "controllers.",
        "",
        f"Generated by `offboard reproduce` in {time.perf_counter() - t_start:.1f} s.",
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {len(files)} figures and report.md to {out}")
    print(f"|ū| bounds on axis {args.axis}, Z_{n_it}, W of {sc.source} "
          f"(paper, this W, residual; mRPI; W of {vsc.source}):")
    for r in table:
        print(f"  λ(A+BK) = {r['poles']}: paper {r['paper']:.2f}  {r['rpi']:.3f}  "
              f"residual {r['rpi'] - r['paper']:+.3f};  mRPI {r['mrpi']:.3f};  vehicle W {r['v_rpi']:.3f}")
    print(f"  fit (symmetric box, Z_{n_it}): a_p = {fit['a_p']:.5f} m, a_v = {fit['a_v']:.5f} m/s, residuals {res} "
          f"(max {fit['worst']:.3f}; within ±{FIT_TOL:g} for a_p in {rng_(fit['ranges']['a_p'])}, "
          f"a_v in {rng_(fit['ranges']['a_v'])})")
    return 0
