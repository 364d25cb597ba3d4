"""What the simulated autopilot counts: setpoints accepted and rejected, commands (denied, unsupported), failsafes."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class AutopilotCounters:
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    commands: int = 0
    commands_denied: int = 0
    commands_unsupported: int = 0
    failsafes: int = 0
