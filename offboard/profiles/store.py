"""Where vehicle profiles live, and which one a vehicle has.

A profile is a scenario file with a [vehicle] section (offboard calibrate writes it). They are kept in one folder:
``$TUBEFLIGHT_PROFILES`` when set, else ``$XDG_CONFIG_HOME/tubeflight/profiles`` (``~/.config/tubeflight/profiles``
when XDG_CONFIG_HOME is not set), one file a vehicle: ``<autopilot>-sys<system id>[-<uid>].toml``. A calibration
the design refused is kept beside it as ``*.refused.toml``, for reading, and is never found. The bundled
vehicle's own profiles ship in the package (offboard/scenarios/bundled-*.toml) and are found too, after the
folder's: a profile you make for the bundled vehicle wins.
"""

from __future__ import annotations

import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from offboard.profiles.identity import VehicleIdentity

BUNDLED = ("bundled-px4.toml", "bundled-ardupilot.toml")


def profile_dir() -> Path:
    """The folder of the user's profiles (module docstring)."""
    env = os.environ.get("TUBEFLIGHT_PROFILES")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base).expanduser() / "tubeflight" / "profiles"


def profile_name(identity: VehicleIdentity) -> str:
    tail = f"-{identity.uid:016x}" if identity.uid else ""
    return f"{identity.autopilot}-sys{identity.system_id}{tail}.toml"


def profile_path(identity: VehicleIdentity) -> Path:
    """Where the profile of this vehicle is written."""
    return profile_dir() / profile_name(identity)


def _vehicle_of(text: str) -> dict | None:
    try:
        v = tomllib.loads(text).get("vehicle")
    except tomllib.TOMLDecodeError:
        return None
    return v if isinstance(v, dict) else None


def _matches(veh: dict | None, identity: VehicleIdentity) -> bool:
    if veh is None or veh.get("autopilot") != identity.autopilot or veh.get("system_id") != identity.system_id:
        return False
    uid = veh.get("uid")
    if not uid:
        return True
    try:  # a profile made on a board with a uid names that board only
        return int(str(uid), 16) == identity.uid
    except ValueError:
        return False


def find_profile(identity: VehicleIdentity) -> Path | str | None:
    """The profile of this vehicle: the user's file (its own name first, then any other file of the folder that
    names this vehicle), else a bundled one ("bundled-px4.toml": a package resource name), else None."""
    folder = profile_dir()
    own = folder / profile_name(identity)
    if own.is_file():
        return own
    if folder.is_dir():
        for p in sorted(folder.glob("*.toml")):
            if p.name.endswith(".refused.toml"):  # what calibrate made but could not certify: never flown by itself
                continue
            try:
                if _matches(_vehicle_of(p.read_text(encoding="utf-8")), identity):
                    return p
            except (OSError, UnicodeDecodeError):
                continue
    for name in BUNDLED:
        res = resources.files("offboard").joinpath("scenarios", name)
        if res.is_file() and _matches(_vehicle_of(res.read_text(encoding="utf-8")), identity):
            return name
    return None


def bundled_path(name: str) -> Path:
    """A bundled profile as a file path (the package is installed as files)."""
    return Path(str(resources.files("offboard").joinpath("scenarios", name)))
