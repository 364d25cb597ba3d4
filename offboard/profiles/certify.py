"""Is a scenario certified on the vehicle about to be flown?

A scenario is certified on a vehicle when it is that vehicle's profile: its [vehicle] section (written by
`offboard calibrate`) names the same autopilot, system id, board uid (when both give one) and firmware, and every
parameter it recorded has the same value on the vehicle now. Its W and E were then identified on this vehicle as
it is, and the tube's guarantee (x̂ - x̄ ∈ Z for every residual in W, so x ∈ X) rests on that. Anything else is
uncertified: the paper's W, a profile of another vehicle, a changed parameter, a firmware update. The verdict
says why, one reason a line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from offboard.control.scenario import Scenario
    from offboard.profiles.identity import VehicleIdentity


class Certification(StrEnum):
    CERTIFIED = "certified"
    UNCERTIFIED = "uncertified"


@dataclass
class Verdict:
    """Certified or not, and why not (empty when certified)."""

    status: Certification
    reasons: list[str] = field(default_factory=list)
    identity: VehicleIdentity | None = None  # the vehicle the verdict is about

    @property
    def certified(self) -> bool:
        return self.status == Certification.CERTIFIED

    def line(self, scenario_name: str) -> str:
        if self.certified:
            return f"the tube is certified on this vehicle (profile {scenario_name})"
        return (f"the tube is NOT certified on this vehicle (scenario {scenario_name}): " + "; ".join(self.reasons)
                + ". Fly `offboard calibrate --connect URL` to make its profile")


def _same(a: float, b: float) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-9)


def certify(scenario: Scenario, identity: VehicleIdentity) -> Verdict:
    """The verdict for flying ``scenario`` on the vehicle ``identity`` (module docstring)."""
    veh = scenario.vehicle
    if veh is None:
        return Verdict(Certification.UNCERTIFIED, ["it was not identified on a vehicle (no [vehicle] section)"],
                       identity)
    why = []
    if veh.get("autopilot") != identity.autopilot:
        why.append(f"it was made on {veh.get('autopilot')}, this vehicle is {identity.autopilot}")
    if "system_id" in veh and veh["system_id"] != identity.system_id:
        why.append(f"it was made on system {veh['system_id']}, this is system {identity.system_id}")
    if veh.get("uid") and int(veh["uid"], 16) != identity.uid:
        why.append(f"it was made on board {veh['uid']}, this is "
                   + (f"{identity.uid:016x}" if identity.uid else "a board that gives no uid"))
    if veh.get("firmware") and veh["firmware"] != identity.firmware:
        why.append(f"firmware {identity.firmware or 'unknown'} now, {veh['firmware']} when it was made")
    for name, value in sorted(veh.get("parameters", {}).items()):
        now = identity.parameters.get(name)
        if now is None:
            why.append(f"{name} could not be read")
        elif not _same(now, value):
            why.append(f"{name} is {now:g}, {value:g} when it was made")
    if why:
        return Verdict(Certification.UNCERTIFIED, why, identity)
    return Verdict(Certification.CERTIFIED, identity=identity)
