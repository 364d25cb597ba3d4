"""tubeflight offboard: tube MPC design and controllers, the asyncio MAVLink agent, and the command line.

The controllers and the design are importable from here (``from offboard import TubeDesign``); they are
loaded lazily so that importing ``offboard`` for the link or the CLI does not pay for the QP stack.
"""

from offboard.errors import ConfigError

_LAZY = {
    "TubeDesign": "offboard.control.design",
    "TubeMPC": "offboard.control.mpc",
    "ModifiedTubeMPC": "offboard.control.mpc",
    "StepResult": "offboard.control.mpc",
    "Scenario": "offboard.control.scenario",
    "load_scenario": "offboard.control.scenario",
}

__all__ = ["ConfigError", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'offboard' has no attribute {name!r}")
