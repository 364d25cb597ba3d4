"""tubeflight offboard: tube MPC design and controllers, the asyncio MAVLink agent, and the command line.

The controllers and the design are importable from here (``from offboard import TubeDesign``). They are
loaded on first use (a module ``__getattr__``), so that importing ``offboard`` for the link or the CLI does not
pay for the QP stack (~0.1 s); the imports under ``TYPE_CHECKING`` below tell type checkers and IDEs what each
name is. ``__version__`` (the installed distribution's, "0+unknown" when not installed) is looked up on first
use too (importlib.metadata alone costs ~0.1 s).

The packages, each by concern (its ``__init__`` says its job, what it may import and what imports it), layers
pointing down:

    errors, vocab, frames   the exception root, the closed vocabularies, the paper's axes <-> NED
    control/      the tube design and the two controllers: pure computation (and sets/)
    link/         the MAVLink 2 link to one vehicle
    autopilots/   one flight sequence per autopilot (PX4, ArduPilot)
    agent/        the asyncio agent that flies a mission over a link
    identify/     models, W and E from flight logs; the excitation flight
    processes/    child processes (the simulator), the task runner (local or Dask)
    logs, plots, progress   the tlog and steps.csv, the PNG plots, the progress bar
    netem/        the UDP fault-injection proxy
    mqtt/         the MQTT bridge
    flights/      the demo flight and the flight summaries the commands share
    montecarlo/, tuning/    the Monte Carlo proof and the paper's tuning sweep
    commands/, cli   one module per subcommand, and the ``offboard`` entry point
"""

from __future__ import annotations

from offboard import _deprecated
from offboard.errors import ConfigError, FlightRefused, TubeflightError

_deprecated.install()  # the flat layout's module paths, for one release (offboard._deprecated)

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing; type checkers read the block below
if TYPE_CHECKING:
    from offboard.control.design import TubeDesign
    from offboard.control.mpc import ModifiedTubeMPC, StepResult, TubeMPC
    from offboard.control.scenario import Scenario, load_scenario

    __version__: str

_LAZY = {
    "TubeDesign": "offboard.control.design",
    "TubeMPC": "offboard.control.mpc",
    "ModifiedTubeMPC": "offboard.control.mpc",
    "StepResult": "offboard.control.mpc",
    "Scenario": "offboard.control.scenario",
    "load_scenario": "offboard.control.scenario",
}

__all__ = ["ConfigError", "FlightRefused", "ModifiedTubeMPC", "Scenario", "StepResult", "TubeDesign", "TubeMPC",
           "TubeflightError", "__version__", "load_scenario"]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tubeflight")
    except PackageNotFoundError:
        return "0+unknown"


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
    elif name == "__version__":
        value = _version()
    else:
        raise AttributeError(f"module 'offboard' has no attribute {name!r}")
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
