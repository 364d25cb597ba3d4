"""The tube phase of the agent: the controller (TubeMPC / ModifiedTubeMPC), the schedule of references (each
held for hold_s of vehicle time; one more may be asked at run time), one MPC step per boundary and its record.

Timing: each MPC step gets the state's vehicle time (t_s = time_boot_ms / 1000) and its age (age_s: the
vehicle's clock now minus t_s, plus the uplink latency RTT / 2, both from the link's TIMESYNC round trips; 0
while unknown, e.g. without `timesync_probe_hz`) for the controller's delay compensation: the median of the
last AGE_MEDIAN_PERIODS boundaries' estimates, every phase's (the take-off's and the transit's too: a state
that waited in the socket while the agent built its controller is one outlier of many), so that the
controller's states lie one dt apart. A per-state age would shift
each predicted state along its path by v times the change of age, a jump of x - x̄ no W of a lockstep
identification holds; the link's jitter about the median acts only through the change of command (the vehicle
flies the last command that much longer or shorter).

Honest reporting (FlightReport.tube_figures): per MPC step of the tube window the in-tube flag, the Z gauge of
x - x̄_0 and whether the controller's one-step residual lay in W; a control period whose boundary state never
came is a stale period. An infeasible QP uses the controller's safe fallback and says so (once per episode).
"""

from __future__ import annotations

import collections
import math
import statistics
import time
from typing import TYPE_CHECKING

import numpy as np

from offboard.agent_base import AgentBase
from offboard.agent_reader import State
from offboard.frames import paper_state_relative
from offboard.vocab import Phase

if TYPE_CHECKING:
    from offboard.agent_types import Controller

AGE_MEDIAN_PERIODS = 51  # the age given to the controller: the median of this many boundaries' estimates


class TubeMixin(AgentBase):
    """The tube MPC part of offboard.agent.Agent."""

    def _init_tube(self) -> None:
        self.ctrl: Controller | None = None  # the controller in command (from the start of the tube phase)
        self._prebuilt = None                 # built before the transit, off the control path
        self._tube_done = None                # a future: the last reference's hold is over
        self._tube_wall0 = 0.0
        self._ref_index = 0
        self._ref_end_ms = 0
        self._hold_ms = int(round(self.cfg.hold_s * 1000))
        self._pending_reference: np.ndarray | None = None  # request_reference: applied at the next boundary
        self._land_requested = False          # request_land: the tube phase ends at the next boundary
        self._last_step = None                # (time_boot_ms, x_rel, StepResult) of the last MPC step
        self._fallback_said = False
        self._prev_step_ms: int | None = None  # the previous MPC step of the tube window (stale periods)
        self._age_s = 0.0                     # the age_s given to the controller at the last step
        self._age_window: collections.deque[float] = collections.deque(maxlen=AGE_MEDIAN_PERIODS)
        self._age_noted_ms: int | None = None  # the state whose age was noted last
        self._age_untrusted = False
        self._age_last: float | None = None  # the last noted state's own estimate (None: untrusted)
        self._gauge_failed = False

    def _make_controller(self, x_rel):
        from offboard.control.mpc import ModifiedTubeMPC, TubeMPC

        if self.cfg.controller == "modified":
            return ModifiedTubeMPC(self.design0)
        return TubeMPC(self.design0, x_rel)

    def _warm_up_controller(self, st: State, tb: int, x_rel=None) -> None:
        """The first MPC step's one-off work (prediction maps, the QP solvers' first solves, P̌_N) done now, after
        this boundary's answer left, at the state (or x_rel) and the age of now: the steps that count start warm. A
        controller without warm_up, or one that fails it, is left as it is (said once)."""
        ctrl = self._prebuilt
        warm = getattr(ctrl, "warm_up", None)
        if warm is None:
            return
        if x_rel is None:
            x_rel = paper_state_relative(self.frame.ned_to_paper_state(st.pos, st.vel), self.references[0])
        if not np.all(np.isfinite(x_rel)):
            return
        age = self.median_age_s()
        if age is None:
            age = self._age_estimate_s(tb)
        try:
            took = warm(x_rel, t_s=tb / 1000.0, age_s=age if age is not None else 0.0)
        except Exception as exc:  # noqa: BLE001 - a controller's warm-up is an optimisation, never a failure
            if not self.report.counters.get("warm_up_failed"):
                self._event(f"controller warm-up failed ({exc!r}); its first steps do that work")
            self.report.counters["warm_up_failed"] = 1
            return
        self.report.counters["warm_step_ms"] = round(float(took) * 1e3, 3)

    def _start_tube(self, x_rel, tb: int) -> None:
        ctrl = self._prebuilt
        self._prebuilt = None
        if ctrl is not None and self.cfg.controller == "tube":
            # TubeMPC: the nominal starts at the measured x (or, when x is in X_N but not in X̄_N, at the
            # modified problem's x̄₀ so that the tube holds from the first step)
            ctrl.reset(np.array(x_rel, dtype=float), anchor_at_first_step=True)
        elif ctrl is None:
            ctrl = self._make_controller(x_rel)
        self.ctrl = ctrl
        self._ref_index = 0
        self.phase = Phase.TUBE
        self.report.tube_start_ms = tb
        self._tube_wall0 = time.monotonic()
        self._ref_end_ms = tb + self._hold_ms
        self._event(f"tube phase: {self.cfg.controller} MPC in command at t_boot = {tb / 1000:.2f} s")

    def _mpc_step(self, st: State, tb: int):
        if self.phase == Phase.TUBE and self._pending_reference is not None:
            r, self._pending_reference = self._pending_reference, None
            self.references = self.references[:self._ref_index + 1] + [r]
            self.report.references_ned.append(tuple(self.frame.paper_position_to_ned(r)))
            self._ref_end_ms = tb  # switch now (below), then hold it for hold_s
        if self.phase == Phase.TUBE and (tb >= self._ref_end_ms or self._land_requested):
            if self._ref_index + 1 < len(self.references) and not self._land_requested:
                self._ref_index += 1
                r = self.references[self._ref_index]
                t_ref = time.perf_counter()
                assert self.ctrl is not None  # the tube phase has a controller
                self.ctrl.set_reference(r)  # rebuilds the QPs for the shifted constraints
                self.report.counters["set_reference_ms_max"] = max(
                    self.report.counters.get("set_reference_ms_max", 0.0), (time.perf_counter() - t_ref) * 1e3)
                self._ref_end_ms += self._hold_ms
                self._event(f"reference {self._ref_index + 1}/{len(self.references)}: {tuple(float(v) for v in r)}")
            else:
                self.phase = Phase.TUBE_DONE
                self.report.tube_end_ms = tb
                self.report.tube_wall_s = time.monotonic() - self._tube_wall0
                if self._tube_done is not None and not self._tube_done.done():
                    self._tube_done.set_result(tb)
        ref = self.references[self._ref_index]
        x_rel = paper_state_relative(self.frame.ned_to_paper_state(st.pos, st.vel), ref)
        self._age_s = self._state_age_s(tb)
        res = self._ctrl_step(x_rel, tb, self._age_s)
        accel = self.safe_accel(res.u)
        if res.status != "optimal" and not self._fallback_said:
            self._fallback_said = True
            self._event(f"QP {res.status} at t_boot = {tb / 1000:.2f} s: using the controller's safe fallback")
        elif res.status == "optimal":
            self._fallback_said = False
        return accel, (x_rel, res, ref)

    def _state_age_s(self, tb: int) -> float:
        """The controller's age_s: from the measurement (vehicle time tb) to when this command takes effect on
        the vehicle = (the vehicle's clock now - tb) + the uplink latency (RTT / 2), from the link's TIMESYNC
        round trips, as the median of the last AGE_MEDIAN_PERIODS boundaries' estimates (see the module
        docstring). 0 while unknown, or when this state's estimate is negative or beyond max_age_s (counted: the
        clock map is off)."""
        if self._age_noted_ms != tb:
            self.note_age(tb)
        if self._age_untrusted:
            self.report.counters["age_untrusted"] = self.report.counters.get("age_untrusted", 0) + 1
            return 0.0
        age = self.median_age_s()
        return 0.0 if age is None else age

    def median_age_s(self) -> float | None:
        """The median of the noted age estimates (s), None before the first."""
        return float(statistics.median(self._age_window)) if self._age_window else None

    def note_age(self, tb: int) -> None:
        """The age estimate of the state at vehicle time tb into the median's window (at every boundary, as the
        state is answered; an unknown one adds nothing, an untrusted one is remembered for _state_age_s)."""
        self._age_noted_ms = tb
        age = self._age_last = self._age_estimate_s(tb)
        self._age_untrusted = age is None
        stats = self.link.stats
        if age is not None and stats.vehicle_time_s() is not None and stats.one_way_s() is not None:
            self._age_window.append(age)

    def _age_estimate_s(self, tb: int) -> float | None:
        """_state_age_s's estimate for one state; None when it is untrusted (negative beyond the clock map's
        error, or beyond max_age_s); 0 while the clock map or the latency is unknown."""
        stats = self.link.stats
        now = stats.vehicle_time_s()
        up = stats.one_way_s()
        if now is None or up is None:
            return 0.0
        age = now - tb / 1000.0 + up * (stats.clock_rate() or 1.0)
        if -stats.CLOCK_TOLERANCE_S <= age < 0.0:  # within the clock map's own error of "no age"
            return 0.0
        if not (0.0 <= age <= self.cfg.max_age_s):
            return None
        return float(age)

    def _ctrl_step(self, x_rel, tb: int, age_s: float):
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

    def _log_step(self, tb, x_rel, res, ref, accel) -> None:
        rep = self.report
        in_window = self.phase == Phase.TUBE  # the answer to the state at tube_end_ms is not the tube phase's
        if in_window:
            rep.steps += 1
            rep.statuses[res.status] += 1
            rep.solve_times_s.append(res.solve_time_s)
            rep.in_tube.append(bool(res.in_tube))
            rep.z_gauge.append(self._gauge(res, x_rel))
            inw = res.residual_in_W
            rep.residual_in_W.append(-1 if inw is None else int(bool(inw)))
            rep.ages_s.append(self._age_s)
            if self._prev_step_ms is not None and tb - self._prev_step_ms > self.dt_ms:
                rep.stale_periods += (tb - self._prev_step_ms + self.dt_ms // 2) // self.dt_ms - 1
            self._prev_step_ms = tb
        self._last_step = (tb, x_rel, res)
        if self.steplog is not None and not self.report.counters.get("steplog_failed"):
            try:
                self._write_step(tb, in_window, res, x_rel, ref, accel)
            except OSError as exc:  # a full disk must not stop the control loop
                self.report.counters["steplog_failed"] = 1
                self._event(f"steps.csv: write failed ({exc}); no more step rows")

    def _write_step(self, tb, in_window, res, x_rel, ref, accel) -> None:
        self.steplog.write(tb, self.phase, res.status, res.in_tube,
                           res.tube_distance, res.solve_time_s, x_rel, res.x_bar, res.u, res.u_bar, ref, accel,
                           residual=res.residual)

    def _telemetry(self, tb, st, log, accel) -> None:
        """Hand one step to the telemetry callback (MQTT); its failure never stops the control loop."""
        v = self.link.vehicle
        x_rel, res, ref = log
        telemetry = self.cfg.telemetry
        assert telemetry is not None  # called only when a telemetry callback is configured
        try:
            telemetry({"time_s": tb / 1000.0, "x": x_rel, "x_bar": res.x_bar, "u": res.u,
                                "u_bar": res.u_bar, "tube_distance": res.tube_distance, "mode": v.mode,
                                "armed": v.armed, "solve_time_s": res.solve_time_s,
                                "status": res.status, "phase": self.phase, "reference": ref,
                                "position_ned": st.pos, "accel_ned": accel})
        except Exception as exc:  # noqa: BLE001 - telemetry is best effort
            n = self.report.counters.get("telemetry_errors", 0)
            self.report.counters["telemetry_errors"] = n + 1
            if n == 0:
                self._event(f"telemetry callback failed (ignored from now on): {exc!r}")

