"""The simulated autopilot's arming: arm/disarm requests, pre-arm checks, the realistic start-up's refusals and
the disarms it does by itself (landed, or no take-off after arming).

Job: who may arm or disarm and when, with each flavour's own result and text (PX4: "Arming denied: ...",
TEMPORARILY_REJECTED while unhealthy; ArduCopter: "PreArm: ..." / "Arm: ...", FAILED). `Arming` owns the arming
times and whether the vehicle has flown since it armed; the flight mode is the mode machine's (sim/autopilot/
autopilot.py), passed in.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from sim.autopilot.battery import Battery
from sim.autopilot.modes import Flavour, Mode
from sim.autopilot.numbers import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
)
from sim.autopilot.param_table import ParamTable
from sim.autopilot.status_texts import StatusTexts

if TYPE_CHECKING:
    from sim.autopilot.startup import Startup


class Arming:
    """Arming, disarming and the landing/pre-flight auto-disarm of one vehicle (`quad.armed` is the truth)."""

    def __init__(self, quad, params: ParamTable, flavour: Flavour, texts: StatusTexts, battery: Battery,
                 startup: Startup | None = None):
        self.quad = quad
        self.params = params
        self.flavour = flavour
        self.texts = texts
        self.battery = battery
        self.startup = startup  # estimator readiness (realistic start-up); None: ready at once
        self.armed_since_us: int | None = None
        self.landed_since_us: int | None = 0
        self.has_flown = False  # left the ground since arming

    @property
    def armed(self) -> bool:
        return bool(self.quad.armed)

    def arm(self, arm: bool, force: bool, now_us: int, mode: Mode, offboard_fresh: bool) -> tuple[int, str]:
        """An arm (arm True) or disarm request: (MAV_RESULT, ''); a refusal is said in a STATUSTEXT."""
        q = self.quad
        if arm:
            if self.armed:
                return MAV_RESULT_ACCEPTED, ""
            if not force:
                refusal = self._realistic_refusal(now_us, mode, offboard_fresh)
                if refusal is not None:
                    self.texts.say(MAV_SEVERITY_CRITICAL, refusal[1])
                    return refusal[0], ""
                reason = self.prearm_failure(mode, offboard_fresh)
                if reason:
                    self.texts.say(MAV_SEVERITY_CRITICAL, reason)
                    return MAV_RESULT_DENIED, ""
            q.armed = True
            self.armed_since_us = now_us
            self.has_flown = False
            self.texts.say(MAV_SEVERITY_INFO, "Armed by external command")
            return MAV_RESULT_ACCEPTED, ""
        if not self.armed:
            return MAV_RESULT_ACCEPTED, ""
        if not q.landed and not force:
            text = "Disarming denied: not landed" if self.flavour == Flavour.PX4 else "PreArm: Disarm denied: flying"
            self.texts.say(MAV_SEVERITY_CRITICAL, text)
            return MAV_RESULT_DENIED, ""
        self.disarm("Disarmed by external command")
        return MAV_RESULT_ACCEPTED, ""

    def _realistic_refusal(self, now_us: int, mode: Mode, offboard_fresh: bool) -> tuple[int, str] | None:
        """Realistic start-up: the real autopilot's result and text for an arm request it refuses (estimator not
        ready, a mode that cannot arm, any other pre-arm failure), or None. PX4 answers every refusal with
        TEMPORARILY_REJECTED and "Arming denied: Resolve system health failures first"; ArduCopter with FAILED
        and an "Arm: ..." text."""
        st = self.startup
        if st is None or not st.realistic:
            return None
        refusal = st.arming_refusal(now_us, mode)
        if refusal is not None:
            return refusal
        if self.flavour == Flavour.PX4:
            if mode in (Mode.LAND, Mode.RTL) or self.prearm_failure(mode, offboard_fresh):
                return MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: Resolve system health failures first\t"
            return None
        if mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):
            return MAV_RESULT_FAILED, f"Arm: {mode} mode not armable"
        reason = self.prearm_failure(mode, offboard_fresh)
        if reason:
            return MAV_RESULT_FAILED, "Arm: " + reason.removeprefix("PreArm: ")
        return None

    def disarm(self, text: str) -> None:
        self.quad.armed = False
        self.armed_since_us = None
        self.texts.say(MAV_SEVERITY_INFO, text)

    def prearm_failure(self, mode: Mode, offboard_fresh: bool) -> str:
        """'' when arming is allowed, else the PX4/ArduPilot-style reason."""
        q = self.quad
        ap = self.flavour == Flavour.ARDUPILOT
        prefix = "PreArm: " if ap else "Arming denied: "
        if not q.landed:
            return prefix + "vehicle not landed"
        roll, pitch, _ = q.euler
        if abs(roll) > math.radians(50) or abs(pitch) > math.radians(50):
            return prefix + "vehicle not level"
        if self.battery.remaining < self.params.si("battery_low_frac"):
            return prefix + "battery low"
        if not np.all(np.isfinite(q.position_ned)):
            return prefix + "no position estimate"
        if not ap:
            if mode == Mode.OFFBOARD and not offboard_fresh:
                return prefix + "offboard signal lost"
            if mode in (Mode.LAND, Mode.RTL):
                return prefix + f"not allowed in {mode.title()} mode"
        else:
            if mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):
                return prefix + f"Mode not armable ({mode})"
        return ""

    def landing_logic(self, now_us: int, mode: Mode, taking_off: bool) -> None:
        """Landing detection and the auto-disarms: landed after a flight (PX4 COM_DISARM_LAND, ArduPilot at
        most 1 s in LAND/RTL), or armed on the ground with no take-off (COM_DISARM_PRFLT)."""
        q = self.quad
        if q.landed:
            if self.landed_since_us is None:
                self.landed_since_us = now_us
                if self.armed and self.has_flown:
                    self.texts.say(MAV_SEVERITY_INFO, "Landing detected")
        else:
            self.landed_since_us = None
        if not self.armed:
            return
        since = self.landed_since_us
        if since is not None and self.armed_since_us is not None:
            since = max(since, self.armed_since_us)  # on the ground since arming (a take-off that never lifted)
        landed_for = (now_us - since) * 1e-6 if since is not None else -1.0
        if q.landed and self.has_flown and not taking_off:
            delay = self.params.si("disarm_land_s")
            if self.flavour == Flavour.ARDUPILOT and mode in (Mode.LAND, Mode.RTL):
                delay = min(delay, 1.0) if delay > 0 else 1.0
            if delay > 0 and landed_for >= delay:
                self.disarm("Disarmed by landing")
                return
        if not self.has_flown and self.armed_since_us is not None:
            prflt = self.params.si("disarm_preflight_s")
            if prflt > 0 and (now_us - self.armed_since_us) * 1e-6 >= prflt:
                self.disarm("Disarmed: no takeoff after arming")
