"""The module paths of the flat layout (0.1), kept for one release: importing one gives the module at its new
path, with a DeprecationWarning that names it (``import offboard.agent_config`` is ``offboard.agent.config``).

``offboard.agent``, ``offboard.link``, ``offboard.mqtt``, ``offboard.montecarlo``, ``offboard.tuning`` and
``offboard.netem`` were modules and are packages now; each package exports what its module did, so those paths
need no alias.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType

OLD_PATHS = {
    "offboard.link_transport": "offboard.link.transport",
    "offboard.link_receive": "offboard.link.receive",
    "offboard.link_send": "offboard.link.send",
    "offboard.link_commands": "offboard.link.commands",
    "offboard.link_modes": "offboard.link.modes",
    "offboard.link_stats": "offboard.link.stats",
    "offboard.link_decode": "offboard.link.decode",
    "offboard.signing": "offboard.link.signing",
    "offboard.statustext": "offboard.link.statustext",
    "offboard.procs": "offboard.processes.children",
    "offboard.simproc": "offboard.processes.simulator",
    "offboard.runner": "offboard.processes.runner",
    "offboard.mqtt_commands": "offboard.mqtt.commands",
    "offboard.mqtt_config": "offboard.mqtt.config",
    "offboard.mqtt_incoming": "offboard.mqtt.incoming",
    "offboard.mqtt_session": "offboard.mqtt.session",
    "offboard.mqtt_telemetry": "offboard.mqtt.telemetry",
    "offboard.montecarlo_loops": "offboard.montecarlo.loops",
    "offboard.montecarlo_report": "offboard.montecarlo.report",
    "offboard.montecarlo_stats": "offboard.montecarlo.stats",
    "offboard.tuning_args": "offboard.tuning.args",
    "offboard.tuning_columns": "offboard.tuning.columns",
    "offboard.tuning_rows": "offboard.tuning.rows",
    "offboard.tuning_spec": "offboard.tuning.spec",
    "offboard.tuning_task": "offboard.tuning.task",
    "offboard.netem_model": "offboard.netem.model",
    "offboard.checks": "offboard.commands.checks",
    "offboard.demo_summary": "offboard.flights.summary",
    "offboard.agent_config": "offboard.agent.config",
    "offboard.agent_report": "offboard.agent.report",
    "offboard.agent_stream": "offboard.agent.streamer",
    "offboard.agent_types": "offboard.agent.protocols",
    "offboard.agent_mission": "offboard.agent.mission",
    "offboard.agent_reader": "offboard.agent.reader",
    "offboard.agent_control": "offboard.agent.control",
    "offboard.agent_tube": "offboard.agent.tube",
}


class _OldPathFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """A finder for the old paths; its loader puts the module at the new path in their place."""

    def find_spec(self, fullname: str, path=None, target=None) -> importlib.machinery.ModuleSpec | None:
        if fullname in OLD_PATHS:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return None  # a placeholder; exec_module puts the real module in its place

    def exec_module(self, module: ModuleType) -> None:
        old = module.__name__
        new = OLD_PATHS[old]
        warnings.warn(f"{old} is deprecated and goes in the next release: import {new} instead",
                      DeprecationWarning, stacklevel=2)
        sys.modules[old] = importlib.import_module(new)  # the import statement returns what is here now


def install() -> None:
    """Put the finder on sys.meta_path once (after the standard finders: a real module always wins)."""
    if not any(isinstance(f, _OldPathFinder) for f in sys.meta_path):
        sys.meta_path.append(_OldPathFinder())
