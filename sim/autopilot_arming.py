"""The simulated autopilot's arming: arm/disarm requests, pre-arm checks, the realistic start-up's refusals and
the disarms it does by itself (landed, or no take-off after arming).

Job: who may arm or disarm and when, with each flavour's own result and text (PX4: "Arming denied: ...",
TEMPORARILY_REJECTED while unhealthy; ArduCopter: "PreArm: ..." / "Arm: ...", FAILED). The state is
`AutopilotBase`'s (sim/autopilot_base.py).
"""

from __future__ import annotations

import math

import numpy as np

from sim.autopilot_base import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    AutopilotBase,
)
from sim.modes import Flavour, Mode


class Arming(AutopilotBase):
    """Arming, disarming and the landing/pre-flight auto-disarm."""

    def arm(self, arm: bool, force: bool = False) -> tuple[int, str]:
        q = self.quad
        if arm:
            if self.armed:
                return MAV_RESULT_ACCEPTED, ""
            if not force:
                refusal = self._realistic_arming_refusal()
                if refusal is not None:
                    self.say(MAV_SEVERITY_CRITICAL, refusal[1])
                    return refusal[0], ""
                reason = self.prearm_failure()
                if reason:
                    self.say(MAV_SEVERITY_CRITICAL, reason)
                    return MAV_RESULT_DENIED, ""
            q.armed = True
            self.armed_since_us = self.now_us
            self.has_flown = False
            self.hold_point = np.array(q.position_ned, dtype=float)
            self.yaw_sp = float(q.euler[2])
            self.say(MAV_SEVERITY_INFO, "Armed by external command")
            return MAV_RESULT_ACCEPTED, ""
        if not self.armed:
            return MAV_RESULT_ACCEPTED, ""
        if not q.landed and not force:
            text = "Disarming denied: not landed" if self.flavour == Flavour.PX4 else "PreArm: Disarm denied: flying"
            self.say(MAV_SEVERITY_CRITICAL, text)
            return MAV_RESULT_DENIED, ""
        self._disarm("Disarmed by external command")
        return MAV_RESULT_ACCEPTED, ""

    def _realistic_arming_refusal(self) -> tuple[int, str] | None:
        """Realistic start-up: the real autopilot's result and text for an arm request it refuses (estimator not
        ready, a mode that cannot arm, any other pre-arm failure), or None. PX4 answers every refusal with
        TEMPORARILY_REJECTED and "Arming denied: Resolve system health failures first"; ArduCopter with FAILED
        and an "Arm: ..." text."""
        st = self.startup
        if st is None or not st.realistic:
            return None
        refusal = st.arming_refusal(self.now_us, self.mode)
        if refusal is not None:
            return refusal
        if self.flavour == Flavour.PX4:
            if self.mode in (Mode.LAND, Mode.RTL) or self.prearm_failure():
                return MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: Resolve system health failures first\t"
            return None
        if self.mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):
            return MAV_RESULT_FAILED, f"Arm: {self.mode} mode not armable"
        reason = self.prearm_failure()
        if reason:
            return MAV_RESULT_FAILED, "Arm: " + reason.removeprefix("PreArm: ")
        return None

    def _disarm(self, text: str) -> None:
        self.quad.armed = False
        self.armed_since_us = None
        self.guided_takeoff = False
        self.say(MAV_SEVERITY_INFO, text)

    def prearm_failure(self) -> str:
        """'' when arming is allowed, else the PX4/ArduPilot-style reason."""
        q = self.quad
        ap = self.flavour == Flavour.ARDUPILOT
        prefix = "PreArm: " if ap else "Arming denied: "
        if not q.landed:
            return prefix + "vehicle not landed"
        roll, pitch, _ = q.euler
        if abs(roll) > math.radians(50) or abs(pitch) > math.radians(50):
            return prefix + "vehicle not level"
        if self.battery_remaining < self.params.si("battery_low_frac"):
            return prefix + "battery low"
        if not np.all(np.isfinite(q.position_ned)):
            return prefix + "no position estimate"
        if not ap:
            if self.mode == Mode.OFFBOARD and not self._offboard_fresh():
                return prefix + "offboard signal lost"
            if self.mode in (Mode.LAND, Mode.RTL):
                return prefix + f"not allowed in {self.mode.title()} mode"
        else:
            if self.mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):
                return prefix + f"Mode not armable ({self.mode})"
        return ""

    def _landing_logic(self) -> None:
        q = self.quad
        if q.landed:
            if self.landed_since_us is None:
                self.landed_since_us = self.now_us
                if self.armed and self.has_flown:
                    self.say(MAV_SEVERITY_INFO, "Landing detected")
        else:
            self.landed_since_us = None
        if not self.armed:
            return
        since = self.landed_since_us
        if since is not None and self.armed_since_us is not None:
            since = max(since, self.armed_since_us)  # on the ground since arming (a take-off that never lifted)
        landed_for = (self.now_us - since) * 1e-6 if since is not None else -1.0
        if q.landed and self.has_flown and not (self.mode == Mode.TAKEOFF or self.guided_takeoff):
            delay = self.params.si("disarm_land_s")
            if self.flavour == Flavour.ARDUPILOT and self.mode in (Mode.LAND, Mode.RTL):
                delay = min(delay, 1.0) if delay > 0 else 1.0
            if delay > 0 and landed_for >= delay:
                self._disarm("Disarmed by landing")
                return
        if not self.has_flown and self.armed_since_us is not None:
            prflt = self.params.si("disarm_preflight_s")
            if prflt > 0 and (self.now_us - self.armed_since_us) * 1e-6 >= prflt:
                self._disarm("Disarmed: no takeoff after arming")

    def _battery(self, dt_s: float) -> None:
        if self.armed:
            self.battery_remaining = max(0.0, self.battery_remaining - dt_s / 1800.0)  # ~30 min endurance
