"""What `python -m sim` is asked to run (`SimConfig`, filled from the flags by sim/__main__.py; the fixed timing is
sim/clock/grid.py). Addresses are (host, port); positions NED in m; home is (lat deg, lon deg, alt m AMSL)."""

from __future__ import annotations

from dataclasses import dataclass

from sim.autopilot.modes import Flavour
from sim.autopilot.startup import StartupKind

DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (lat deg, lon deg, alt m AMSL)


@dataclass
class SimConfig:
    """Everything `python -m sim` takes (see sim/__main__.py for the flags). Addresses are (host, port)."""

    autopilot: str = Flavour.PX4
    instance: int = 0
    udp_listen: tuple[str, int] | None = None
    udp_remote: tuple[str, int] | None = None
    gcs_listen: tuple[str, int] | None = None  # None: default; ("", 0) off
    gcs_remote: tuple[str, int] | None = None
    tcp: tuple[str, int] | None = None
    gcs_enabled: bool = True
    tcp_enabled: bool | None = None  # None: on for ardupilot only
    speedup: float = 1.0
    lockstep: bool = False
    lockstep_period_s: float = 0.1
    lockstep_timeout_s: float = 0.5
    lockstep_wait_start: bool = False  # hold at t = 0 until the first setpoint (runs reproducible from t = 0)
    seed: int = 0
    vehicle: str = "x500"
    start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    home: tuple[float, float, float] = DEFAULT_HOME
    disturbances: object = None  # sim.physics.disturbances.DisturbanceConfig or None
    duration_s: float | None = None
    quiet: bool = False
    signing_key: bytes | None = None  # 32-byte MAVLink 2 signing key (sim/wire/signing.py); None: unsigned links
    startup: str = StartupKind.REALISTIC  # estimator warm-up, arming refusals, chunked texts (sim/autopilot/startup.py)
    estimator_warmup_s: float | None = None  # warm-up length in vehicle seconds (None: per flavour)
    estimate_noise: str = "off"  # off | px4-sih | mocap (sim/autopilot/estimate_noise.py)

    def resolved(self) -> SimConfig:
        """Fill the instance-dependent defaults (PX4 SITL / ArduPilot SITL port conventions)."""
        i = int(self.instance)
        if not 0 <= i <= 200:
            raise ValueError("instance must be in 0..200")
        c = SimConfig(**self.__dict__)
        c.udp_listen = c.udp_listen or ("127.0.0.1", 14580 + i)
        c.udp_remote = c.udp_remote or ("127.0.0.1", 14540 + i)
        c.gcs_listen = c.gcs_listen or ("127.0.0.1", 18570 + i)
        c.gcs_remote = c.gcs_remote or ("127.0.0.1", 14550)
        if c.tcp_enabled is None:
            c.tcp_enabled = c.autopilot == Flavour.ARDUPILOT or self.tcp is not None
        c.tcp = c.tcp or ("127.0.0.1", 5760 + 10 * i)
        return c

    @property
    def system_id(self) -> int:
        return 1 + int(self.instance)


def address(value: tuple[str, int] | None) -> tuple[str, int]:
    """An address of a resolved SimConfig (SimConfig.resolved() fills every one)."""
    assert value is not None, "SimConfig.resolved() fills every address"
    return value
