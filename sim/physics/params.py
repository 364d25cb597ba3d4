"""Vehicle parameters (SI units) loaded from the TOML files in sim/physics/vehicles/ (x500 default, crazyflie small).

Frames: body FRD (x forward, y right, z down), world NED. Rotors in PX4 "quad x" order:
1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW), 4 rear-right (CW), spin seen from above.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

PARAMS_DIR = Path(__file__).with_name("vehicles")
DEFAULT_VEHICLE = "x500"


@dataclass(frozen=True)
class VehicleParams:
    """Physical, rotor and attitude-controller parameters of one quadrotor (SI units, FRD body frame)."""

    name: str
    mass_kg: float
    inertia_kgm2: tuple[float, float, float]  # diagonal (Ixx, Iyy, Izz)
    arm_length_m: float
    thrust_min_n: float  # per rotor
    thrust_max_n: float  # per rotor
    moment_ratio_m: float  # yaw torque per newton of rotor thrust
    time_constant_up_s: float
    time_constant_down_s: float
    k_R_per_s2: tuple[float, float, float]
    k_omega_per_s: tuple[float, float, float]
    max_angular_accel_radps2: float  # roll/pitch clip of the attitude controller's angular acceleration
    max_yaw_rate_radps: float  # yaw-rate limit of the heading loop
    max_tilt_deg: float
    thrust_min_fraction: float
    thrust_max_fraction: float
    step_s: float = 0.001
    gravity_mps2: float = 9.80665

    def __post_init__(self):
        def positive(name, value):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number (got {value!r}); fix the parameter file")

        for name in ("mass_kg", "arm_length_m", "thrust_max_n", "moment_ratio_m", "time_constant_up_s",
                     "time_constant_down_s", "max_angular_accel_radps2", "max_yaw_rate_radps", "step_s"):
            positive(name, getattr(self, name))
        if not (math.isfinite(self.gravity_mps2) and self.gravity_mps2 >= 0.0):
            raise ValueError(f"gravity_mps2 must be >= 0 (got {self.gravity_mps2!r})")
        for name in ("inertia_kgm2", "k_R_per_s2", "k_omega_per_s"):
            values = getattr(self, name)
            if len(values) != 3:
                raise ValueError(f"{name} must have 3 entries (roll, pitch, yaw axes); got {len(values)}")
            for v in values:
                positive(name, v)
        if not 0.0 <= self.thrust_min_n < self.thrust_max_n:
            raise ValueError("thrust_min_n must satisfy 0 <= thrust_min_n < thrust_max_n")
        if not 0.0 < self.max_tilt_deg < 89.0:
            raise ValueError(f"max_tilt_deg must be in (0, 89) degrees (got {self.max_tilt_deg})")
        if not 0.0 <= self.thrust_min_fraction < self.thrust_max_fraction <= 1.0:
            raise ValueError("need 0 <= thrust_min_fraction < thrust_max_fraction <= 1")
        if self.thrust_max_fraction * 4 * self.thrust_max_n <= self.mass_kg * self.gravity_mps2:
            raise ValueError("the vehicle cannot hover: thrust_max_fraction * 4 * thrust_max_n <= mass * g")
        if self.step_s > 0.002:
            raise ValueError(f"step_s must be <= 0.002 s (500 Hz or faster); got {self.step_s}")

    @property
    def rotor_offset_m(self) -> float:
        """Rotor x and y offset |x_i| = |y_i| = arm / sqrt(2) (x configuration)."""
        return self.arm_length_m / math.sqrt(2.0)

    @property
    def max_tilt_rad(self) -> float:
        return math.radians(self.max_tilt_deg)

    @property
    def hover_thrust_n(self) -> float:
        """Total thrust in hover, m g."""
        return self.mass_kg * self.gravity_mps2

    @property
    def max_accel_up_mps2(self) -> float:
        """Largest upward kinematic acceleration the attitude layer commands: T_max / m - g."""
        return self.thrust_max_fraction * 4 * self.thrust_max_n / self.mass_kg - self.gravity_mps2

    def with_(self, **changes) -> VehicleParams:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    @classmethod
    def from_toml(cls, path: str | Path) -> VehicleParams:
        """Read a parameter file (sections [body], [rotors], [attitude], [physics]; units in the key names)."""
        path = Path(path)
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except FileNotFoundError:
            raise ValueError(f"vehicle parameter file {path} not found; use one of {available_vehicles()} "
                             "or an existing .toml path") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: not valid TOML ({e}); fix the file") from None
        flat = {"name": doc.get("name", path.stem)}
        for section in ("body", "rotors", "attitude", "physics"):
            for key, value in doc.get(section, {}).items():
                flat[key] = tuple(float(v) for v in value) if isinstance(value, list) else value
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(flat) - known)
        if unknown:
            raise ValueError(f"{path}: unknown parameter(s) {unknown}; known: {sorted(known)}")
        try:
            return cls(**flat)
        except TypeError as e:
            raise ValueError(f"{path}: missing parameter(s): {e}") from None


def available_vehicles() -> list[str]:
    """Names of the bundled parameter files (sim/params/*.toml)."""
    return sorted(p.stem for p in PARAMS_DIR.glob("*.toml"))


def load_params(vehicle: str | Path | VehicleParams | None = None) -> VehicleParams:
    """VehicleParams from a bundled name ('x500', 'crazyflie'), a .toml path, or pass-through; None -> x500."""
    if vehicle is None:
        vehicle = DEFAULT_VEHICLE
    if isinstance(vehicle, VehicleParams):
        return vehicle
    text = str(vehicle)
    if text in available_vehicles():
        return VehicleParams.from_toml(PARAMS_DIR / f"{text}.toml")
    if text.endswith(".toml"):
        return VehicleParams.from_toml(text)
    raise ValueError(f"unknown vehicle {text!r}; use one of {available_vehicles()} or a path to a .toml file")
