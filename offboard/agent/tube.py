"""TubePhase: the tube phase of the agent: the controller (TubeMPC / ModifiedTubeMPC), the schedule of
references (each held for hold_s of vehicle time; one more may be asked at run time), one MPC step per boundary
and its record.

Timing: each MPC step gets the state's vehicle time (t_s = time_boot_ms / 1000) and its age (offboard.agent.ages:
the median age of the boundary states) for the controller's delay compensation.

Honest reporting (FlightReport.tube_figures): per MPC step of the tube window the in-tube flag, the Z gauge of
x - x̄_0 and whether the controller's one-step residual lay in W; a control period whose boundary state never
came is a stale period. An infeasible QP uses the controller's safe fallback and says so (once per episode).
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from offboard.frames import paper_state_relative
from offboard.vocab import Phase

if TYPE_CHECKING:
    from offboard.agent.ages import StateAges
    from offboard.agent.flight import FlightState
    from offboard.agent.protocols import Controller
    from offboard.agent.reader import State


class TubePhase:
    """The tube MPC part of the agent: builds the controller before arming (``prepare``), starts it at the
    take-over (``start``), answers each tube-phase boundary (``step``) and records it (``log_step``)."""

    def __init__(self, flight: FlightState, ages: StateAges, steplog=None):
        self.flight = flight
        self.ages = ages
        self.steplog = steplog
        self.report = flight.report
        self.ctrl: Controller | None = None  # the controller in command (from the start of the tube phase)
        self.prebuilt: Any = None             # built before the transit, off the control path
        self.done: asyncio.Future | None = None  # the last reference's hold is over (set by the mission)
        self._tube_wall0 = 0.0
        self._ref_index = 0
        self._ref_end_ms = 0
        self._hold_ms = int(round(flight.cfg.hold_s * 1000))
        self.pending_reference: np.ndarray | None = None  # request_reference: applied at the next boundary
        self.land_requested = False           # request_land: the tube phase ends at the next boundary
        self.last_step: tuple | None = None   # (time_boot_ms, x_rel, StepResult) of the last MPC step
        self._fallback_said = False
        self._prev_step_ms: int | None = None  # the previous MPC step of the tube window (stale periods)
        self._age_s = 0.0                     # the age_s given to the controller at the last step
        self._gauge_failed = False

    def make_controller(self, x_rel):
        from offboard.control.mpc import ModifiedTubeMPC, TubeMPC

        if self.flight.cfg.controller == "modified":
            return ModifiedTubeMPC(self.flight.design0)
        return TubeMPC(self.flight.design0, x_rel)

    def prepare(self, x0_rel, st: State) -> None:
        """Build the QPs and do the first step's one-off work now (at the newest state st's time), long before the
        control path needs them (the build blocks the loop for up to a few hundred ms: states then queue up; x̄_0
        is reset at tube start)."""
        self.prebuilt = self.make_controller(x0_rel)
        self.warm_up(st, st.time_boot_ms, x_rel=x0_rel)

    def feasible_start(self, x_rel) -> bool:
        """x_rel in the controller's feasible set: X̄_N (TubeMPC, x̄_0 = x) or X_N (ModifiedTubeMPC)."""
        x_rel = np.asarray(x_rel, dtype=float)
        if not np.all(np.isfinite(x_rel)):
            return False
        if self.flight.cfg.controller == "tube":
            from offboard.control.mpc import TubeMPC  # loaded already: by make_controller or for prebuilt

            ctrl = self.prebuilt if self.prebuilt is not None else self.make_controller(x_rel)
            assert isinstance(ctrl, TubeMPC)  # controller "tube"
            self.prebuilt = ctrl
            return bool(ctrl._nominal_feasible(x_rel))
        return bool(self.flight.design0.contains_initial_state(x_rel))

    def warm_up(self, st: State, tb: int, x_rel=None) -> None:
        """The first MPC step's one-off work (prediction maps, the QP solvers' first solves, P̌_N) done now, after
        this boundary's answer left, at the state (or x_rel) and the age of now: the steps that count start warm. A
        controller without warm_up, or one that fails it, is left as it is (said once)."""
        ctrl = self.prebuilt
        warm = getattr(ctrl, "warm_up", None)
        if warm is None:
            return
        flight = self.flight
        if x_rel is None:
            x_rel = paper_state_relative(flight.frame.ned_to_paper_state(st.pos, st.vel), flight.references[0])
        if not np.all(np.isfinite(x_rel)):
            return
        try:
            took = warm(x_rel, t_s=tb / 1000.0, age_s=self.ages.warm_up_age_s(tb))
        except Exception as exc:  # noqa: BLE001 - a controller's warm-up is an optimisation, never a failure
            if not self.report.counters.get("warm_up_failed"):
                flight.event(f"controller warm-up failed ({exc!r}); its first steps do that work")
            self.report.counters["warm_up_failed"] = 1
            return
        self.report.counters["warm_step_ms"] = round(float(took) * 1e3, 3)

    def start(self, x_rel, tb: int) -> None:
        """The take-over: the controller in command from the state x_rel at vehicle time tb (ms)."""
        flight = self.flight
        ctrl = self.prebuilt
        self.prebuilt = None
        if ctrl is not None and flight.cfg.controller == "tube":
            # TubeMPC: the nominal starts at the measured x (or, when x is in X_N but not in X̄_N, at the
            # modified problem's x̄₀ so that the tube holds from the first step)
            ctrl.reset(np.array(x_rel, dtype=float), anchor_at_first_step=True)
        elif ctrl is None:
            ctrl = self.make_controller(x_rel)
        self.ctrl = ctrl
        self._ref_index = 0
        flight.phase = Phase.TUBE
        self.report.tube_start_ms = tb
        self._tube_wall0 = time.monotonic()
        self._ref_end_ms = tb + self._hold_ms
        flight.event(f"tube phase: {flight.cfg.controller} MPC in command at t_boot = {tb / 1000:.2f} s")

    def step(self, st: State, tb: int):
        """One MPC step for the boundary state st at vehicle time tb (ms): (the NED acceleration to send, finite
        and inside U; the step's record (x_rel, StepResult, reference))."""
        flight = self.flight
        if flight.phase == Phase.TUBE and self.pending_reference is not None:
            r, self.pending_reference = self.pending_reference, None
            flight.references = flight.references[:self._ref_index + 1] + [r]
            self.report.references_ned.append(tuple(flight.frame.paper_position_to_ned(r)))
            self._ref_end_ms = tb  # switch now (below), then hold it for hold_s
        if flight.phase == Phase.TUBE and (tb >= self._ref_end_ms or self.land_requested):
            if self._ref_index + 1 < len(flight.references) and not self.land_requested:
                self._ref_index += 1
                r = flight.references[self._ref_index]
                t_ref = time.perf_counter()
                assert self.ctrl is not None  # the tube phase has a controller
                self.ctrl.set_reference(r)  # rebuilds the QPs for the shifted constraints
                self.report.counters["set_reference_ms_max"] = max(
                    self.report.counters.get("set_reference_ms_max", 0.0), (time.perf_counter() - t_ref) * 1e3)
                self._ref_end_ms += self._hold_ms
                flight.event(f"reference {self._ref_index + 1}/{len(flight.references)}: "
                             f"{tuple(float(v) for v in r)}")
            else:
                flight.phase = Phase.TUBE_DONE
                self.report.tube_end_ms = tb
                self.report.tube_wall_s = time.monotonic() - self._tube_wall0
                if self.done is not None and not self.done.done():
                    self.done.set_result(tb)
        ref = flight.references[self._ref_index]
        x_rel = paper_state_relative(flight.frame.ned_to_paper_state(st.pos, st.vel), ref)
        self._age_s = self.ages.controller_age_s(tb)
        res = self.ctrl_step(x_rel, tb, self._age_s)
        accel = flight.safe_accel(res.u)
        if res.status != "optimal" and not self._fallback_said:
            self._fallback_said = True
            flight.event(f"QP {res.status} at t_boot = {tb / 1000:.2f} s: using the controller's safe fallback")
        elif res.status == "optimal":
            self._fallback_said = False
        return accel, (x_rel, res, ref)

    def ctrl_step(self, x_rel, tb: int, age_s: float):
        """controller.step with the measurement's vehicle time (s) and age (s)."""
        assert self.ctrl is not None  # the tube phase has a controller
        return self.ctrl.step(x_rel, t_s=tb / 1000.0, age_s=age_s)

    def _gauge(self, res, x_rel) -> float:
        """The Minkowski gauge of x - x̄_0 in Z: the controller's own (StepResult.z_gauge; inf for a non-finite
        x), else, for a controller that gives none, from its design's Z; nan when that fails too."""
        g = res.z_gauge
        if g is not None:
            self.report.z_gauge_source = "controller"
            g = float(g)
            return g if not math.isnan(g) else math.inf
        if self._gauge_failed:
            return math.nan
        try:
            x, x_bar = np.asarray(x_rel, dtype=float), np.asarray(res.x_bar, dtype=float)
            if not np.all(np.isfinite(x - x_bar)):
                return math.inf
            assert self.ctrl is not None  # the tube phase has a controller
            g = float(self.ctrl.design.z_gauge(x, x_bar))
            self.report.z_gauge_source = self.report.z_gauge_source or "agent"
            return g
        except Exception:  # noqa: BLE001 - a design whose Z the agent cannot gauge
            self._gauge_failed = True
            return math.nan

    def log_step(self, tb, x_rel, res, ref, accel) -> None:
        """The step's record: the tube window's figures, the last step, the steps.csv row, the telemetry."""
        rep = self.report
        in_window = self.flight.phase == Phase.TUBE  # the answer to the state at tube_end_ms is not the tube phase's
        if in_window:
            rep.steps += 1
            rep.statuses[res.status] += 1
            rep.solve_times_s.append(res.solve_time_s)
            rep.in_tube.append(bool(res.in_tube))
            rep.z_gauge.append(self._gauge(res, x_rel))
            inw = res.residual_in_W
            rep.residual_in_W.append(-1 if inw is None else int(bool(inw)))
            if inw is False:
                self._note_w_excess(res.residual)
            rep.ages_s.append(self._age_s)
            dt_ms = self.flight.dt_ms
            if self._prev_step_ms is not None and tb - self._prev_step_ms > dt_ms:
                rep.stale_periods += (tb - self._prev_step_ms + dt_ms // 2) // dt_ms - 1
            self._prev_step_ms = tb
        self.last_step = (tb, x_rel, res)
        if self.steplog is not None and not self.report.counters.get("steplog_failed"):
            try:
                self._write_step(tb, in_window, res, x_rel, ref, accel)
            except OSError as exc:  # a full disk must not stop the control loop
                self.report.counters["steplog_failed"] = 1
                self.flight.event(f"steps.csv: write failed ({exc}); no more step rows")

    def _note_w_excess(self, w) -> None:
        """Per paper axis, the W gauge (max over W's facets of a.w / b: > 1 outside) of a residual outside W,
        the largest so far (the verdict after landing says by how much W was left, and where)."""
        design = getattr(self.ctrl, "design", None)
        if w is None or design is None:
            return
        w = np.asarray(w, dtype=float)
        for a in getattr(design, "axes", ()):
            W = a.W_pv if getattr(a, "W_pv", None) is not None else a.W
            idx = list(a.state_index)
            if W.dim != len(idx) or not np.all(np.isfinite(w[idx])):
                continue
            g = float(np.max(W.A @ w[idx] / W.b))
            names = [("x", "y", "z")[k // 2] for k in idx[::2]]
            key = names[0] if len(names) == 1 else "xyz"
            if g > max(1.0, self.report.w_excess.get(key, 0.0)):  # the axes this residual left W on
                self.report.w_excess[key] = round(g, 4)

    def _write_step(self, tb, in_window, res, x_rel, ref, accel) -> None:
        self.steplog.write(tb, self.flight.phase, res.status, res.in_tube,
                           res.tube_distance, res.solve_time_s, x_rel, res.x_bar, res.u, res.u_bar, ref, accel,
                           residual=res.residual)

    def send_telemetry(self, tb, st, log, accel) -> None:
        """Hand one step to the telemetry callback (MQTT); its failure never stops the control loop."""
        flight = self.flight
        v = flight.link.vehicle
        x_rel, res, ref = log
        telemetry = flight.cfg.telemetry
        assert telemetry is not None  # called only when a telemetry callback is configured
        try:
            telemetry({"time_s": tb / 1000.0, "x": x_rel, "x_bar": res.x_bar, "u": res.u,
                                "u_bar": res.u_bar, "tube_distance": res.tube_distance, "mode": v.mode,
                                "armed": v.armed, "solve_time_s": res.solve_time_s,
                                "status": res.status, "phase": flight.phase, "reference": ref,
                                "position_ned": st.pos, "accel_ned": accel})
        except Exception as exc:  # noqa: BLE001 - telemetry is best effort
            if flight.count("telemetry_errors") == 0:
                flight.event(f"telemetry callback failed (ignored from now on): {exc!r}")

