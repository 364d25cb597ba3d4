"""Tube MPC design and controllers: pure computation, no I/O, no MAVLink (paper axes x, y, z up; SI units).

    scenario.py     load_scenario(path=None) -> Scenario (validated TOML; ConfigError names the field)
    model.py        eq. (6) per axis and coupled 6-D, place_poles / lqr_gain, terminal_cost (Q_f of (14))
    disturbance.py  W from the [disturbance] acceleration bounds (outer polytope of the ZOH-integrated box)
    design.py       TubeDesign: K, W, Z, X̄ = X ⊖ Z, Ū = U ⊖ KZ, K_f, Q_f, X̄_f, X̄_N (per axis or coupled 6-D)
    tubes.py        the reference-independent part: per axis K, W, Z, KZ, Ū; per block K_f, Q_f, E
    axis_design.py  AxisDesign: one block's finished sets and gains
    design_checks.py  the refusals (Z ⊄ X, a reference outside X ⊖ Z, X̄_f not invariant)
    design_json.py  the --json object of `offboard design`
    qp/             the condensed parametric QPs of P_N and P̌_N, built once (problem.py; QPBackend,
                    make_solver), one module per backend: daqp.py, proxsuite.py, qpsolvers.py
    mpc.py          TubeMPC (4.1), ModifiedTubeMPC (4.2)
    tube_controller.py  the step both share: setup, the step, the safe fallback, reference changes
    prediction.py   delay compensation (the lag states, ZOH prediction maps) and the one-step residual
    step_maps.py    the QP blocks, the post-processing product P, the active-set batch
    step_result.py  StepResult (one step's u, status, tube margins, nominal arrays) and its layout
    closed_loop.py  simulate(design, "tube" | "modified", x0, steps, seed) on the linear model

May import: sets, numpy, scipy and the QP solvers; offboard.errors. Nothing of the link, the agent or I/O.
Imported by: everything above it: offboard.agent (the controllers), offboard.identify (the design check),
offboard.montecarlo, offboard.tuning, offboard.flights, offboard.commands, benchmarks.
"""
