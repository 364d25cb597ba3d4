"""`python -m sim [options]`: run the simulated MAVLink vehicle.

Prints one line beginning "sim ready" (where it listens and sends), then flies until SIGINT/SIGTERM
(clean exit 0) or --duration sim seconds. Bad options: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import math
import sys


def _vec3(text: str, what: str, bound: float = 1e4, unit: str = "m") -> tuple[float, float, float]:
    from sim.checks import shown

    try:
        if not str(text).isascii() or len(str(text)) > 400:
            raise ValueError
        parts = [float(x) for x in str(text).replace(" ", "").split(",")]
    except ValueError:
        raise ValueError(f"{what}: {shown(text)} is not three numbers n,e,d; give e.g. 0,0,-1") from None
    if len(parts) != 3 or not all(math.isfinite(v) and abs(v) <= bound for v in parts):
        raise ValueError(f"{what}: {shown(text)} must be three finite numbers n,e,d (NED) in "
                         f"[-{bound:g}, {bound:g}] {unit}")
    return parts[0], parts[1], parts[2]


def build_parser(prog: str = "python -m sim") -> argparse.ArgumentParser:
    from sim.checks import OneLineParser, number

    p = OneLineParser(prog=prog, description="A MAVLink 2 quadrotor that PX4/ArduPilot clients fly (NED, SI units).")
    add_arguments(p)
    p.add_argument("--fleet", type=number(1, 100, "vehicles", integer=True), default=None, metavar="N",
                   help="serve N vehicles from this one process: vehicle k is exactly `--instance I+k` (its own "
                        "ports and system id; I = --instance); every other flag applies to all; not with "
                        "--lockstep or explicit ports (sim/vehicle/fleet.py)")
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The sim's options (shared with `offboard sim`, which passes them through unchanged)."""
    from sim.autopilot.modes import Flavour
    from sim.autopilot.startup import StartupKind
    from sim.checks import number

    g = p.add_argument_group("autopilot and links")
    g.add_argument("--autopilot", choices=[f.value for f in Flavour], default=Flavour.PX4.value,
                   help="flavour (default px4)")
    g.add_argument("--instance", type=number(0, 200, "", integer=True), default=0,
                   help="I: offsets ports and system id (sysid 1+I)")
    g.add_argument("--udp-listen", metavar="HOST:PORT", help="offboard link listen (default 127.0.0.1:14580+I)")
    g.add_argument("--udp-remote", metavar="HOST:PORT", help="offboard link remote (default 127.0.0.1:14540+I)")
    g.add_argument("--gcs-listen", metavar="HOST:PORT",
                   help="GCS link listen (default 127.0.0.1:18570+I; 'off' disables the GCS link)")
    g.add_argument("--gcs-remote", metavar="HOST:PORT", help="GCS link remote (default 127.0.0.1:14550)")
    g.add_argument("--tcp", metavar="HOST:PORT",
                   help="TCP endpoint (ardupilot default 127.0.0.1:5760+10*I; 'off' disables)")
    g.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing: FILE holds 32 raw bytes or a passphrase (key = SHA-256), mode 600; "
                        "all sent frames are signed, unsigned/forged/replayed ones (but HEARTBEAT, RADIO_STATUS) "
                        "dropped")
    g.add_argument("--home", metavar="LAT,LON,ALT",
                   help="home (deg, deg, m AMSL) of the NED origin (default PX4 SITL 47.397742,8.545594,488)")
    c = p.add_argument_group("clock")
    m = c.add_mutually_exclusive_group()
    m.add_argument("--speedup", type=number(0.01, 1e9, "x real time"), default=None,
                   help="run S times faster than real time (default 1)")
    m.add_argument("--lockstep", action="store_true",
                   help="hold at each lockstep boundary until the setpoint answering it arrives")
    c.add_argument("--lockstep-period", type=number(0.001, 10, "s"), default=0.1,
                   help="sim seconds between lockstep boundaries (default 0.1)")
    c.add_argument("--lockstep-timeout", type=number(0.01, 60, "s"), default=0.5,
                   help="wall seconds to wait for an answer (default 0.5)")
    c.add_argument("--lockstep-wait-start", action="store_true",
                   help="lockstep: hold at t=0 until the first setpoint arrives (runs reproducible from t=0)")
    c.add_argument("--seed", type=number(0, 2**32 - 1, "", integer=True), default=0,
                   help="random disturbance and estimate-noise seed (default 0)")
    c.add_argument("--duration", type=number(0.001, 1e7, "s"), default=None, help="exit after S sim seconds")
    r = p.add_argument_group("realism (timing in vehicle time)")
    r.add_argument("--startup", choices=[k.value for k in StartupKind], default=StartupKind.REALISTIC.value,
                   help="realistic (default): estimator warm-up, arming refused with the autopilot's own reasons until "
                        "ready, mode rules for arming, chunked long STATUSTEXT, ArduPilot waits for a TCP client; "
                        "instant: ready at t = 0")
    r.add_argument("--estimator-warmup", type=number(0, 3600, "s"), default=None, metavar="S",
                   help="warm-up length in vehicle seconds (default: PX4 35, ArduPilot 41.6, as the real autopilots)")
    r.add_argument("--estimate-noise", choices=("off", "px4-sih", "mocap"), default="off",
                   help="noise on the published estimate (default off; px4-sih ~0.08 m, 0.08 m/s; mocap ~1 mm, 1 cm/s)")
    v = p.add_argument_group("vehicle and disturbances (NED, per unit mass)")
    v.add_argument("--vehicle", default="x500", help="x500 | crazyflie | path to a parameter .toml (default x500)")
    v.add_argument("--start-ned", metavar="N,E,D", default="0,0,0",
                   help="start position (m); D < 0 starts armed, hovering in Hold")
    v.add_argument("--start-yaw", type=number(-360, 360, "deg"), default=0.0, help="start yaw (deg)")
    v.add_argument("--wall-point", metavar="N,E,D", help="a point of the wall plane (m)")
    v.add_argument("--wall-normal", metavar="N,E,D", help="unit normal from the wall into free space")
    v.add_argument("--wall-accel", type=number(0, 100, "m/s^2"), default=0.0,
                   help="peak pull toward the wall at the wall (m/s^2)")
    v.add_argument("--wall-decay", type=number(0, 1000, "m"), default=0.0, help="decay length of the pull (m)")
    v.add_argument("--random-accel", type=number(0, 100, "m/s^2"), default=0.0,
                   help="uniform random accel per axis in [-R, R] (m/s^2)")
    v.add_argument("--random-hold", type=number(0.001, 10, "s"), default=0.02, help="hold time of each random draw (s)")
    v.add_argument("--wind", metavar="N,E,D", help="constant wind (m/s)")
    v.add_argument("--drag", type=number(0, 100, "1/s"), default=0.0,
                   help="linear drag coefficient on air-relative velocity (1/s)")
    p.add_argument("--quiet", action="store_true",
                   help="no event log on stderr (the ready line and the one-line exit summary stay)")
    p.add_argument("--truth-log", metavar="FILE", default=None,
                   help="write the true state (vehicle time, NED position and velocity, the estimate's error) as "
                        "CSV at 50 Hz of vehicle time (sim/truth/csv_log.py); `offboard identify LOG FILE` pairs it")
    from sim.truth.mqtt import add_arguments as add_mqtt_arguments

    add_mqtt_arguments(p)  # --mqtt URL --mqtt-vehicle NAME --mqtt-rate HZ (vehicle truth; sim/truth/mqtt.py)


def config_from_args(args):
    """argparse namespace -> sim.vehicle.config.SimConfig; ValueError with the option name on bad input."""
    from sim.vehicle.config import DEFAULT_HOME, SimConfig
    from sim.wire.mavlink_io import parse_hostport

    def addr(value, what):
        return None if value is None else parse_hostport(value, what)

    def off(value):
        return value is not None and str(value).strip().lower() in ("off", "none", "0")

    if args.instance < 0 or args.instance > 200:
        raise ValueError("--instance: must be in 0..200")
    speedup = 1.0 if args.speedup is None else args.speedup
    if not (math.isfinite(speedup) and speedup > 0):
        raise ValueError("--speedup: must be > 0 (e.g. 10 for ten times real time)")
    if args.lockstep_period <= 0 or abs(args.lockstep_period * 1000 - round(args.lockstep_period * 1000)) > 1e-6:
        raise ValueError("--lockstep-period: must be a positive multiple of 0.001 s (e.g. 0.1)")
    if args.lockstep_wait_start and not args.lockstep:
        raise ValueError("--lockstep-wait-start: only with --lockstep")
    if not args.lockstep_timeout > 0:
        raise ValueError("--lockstep-timeout: must be > 0 s")
    if args.duration is not None and not args.duration > 0:
        raise ValueError("--duration: must be > 0 sim seconds")
    home = DEFAULT_HOME
    if args.home:
        home = _vec3(args.home, "--home")
        if not (-90 <= home[0] <= 90 and -180 <= home[1] <= 180):
            raise ValueError("--home: latitude must be in [-90, 90] and longitude in [-180, 180] degrees")
    start = _vec3(args.start_ned, "--start-ned")
    from sim.autopilot.estimate_noise import check_preset
    from sim.autopilot.startup import check_startup

    check_startup(args.startup, args.estimator_warmup)
    check_preset(args.estimate_noise)
    disturbances = _disturbances(args)
    return SimConfig(
        autopilot=args.autopilot, instance=args.instance,
        udp_listen=addr(args.udp_listen, "--udp-listen"), udp_remote=addr(args.udp_remote, "--udp-remote"),
        gcs_listen=None if off(args.gcs_listen) else addr(args.gcs_listen, "--gcs-listen"),
        gcs_remote=addr(args.gcs_remote, "--gcs-remote"), gcs_enabled=not off(args.gcs_listen),
        tcp=None if off(args.tcp) else addr(args.tcp, "--tcp"),
        tcp_enabled=False if off(args.tcp) else (True if args.tcp else None),
        speedup=speedup, lockstep=args.lockstep, lockstep_period_s=args.lockstep_period,
        lockstep_timeout_s=args.lockstep_timeout, lockstep_wait_start=args.lockstep_wait_start, seed=args.seed,
        vehicle=args.vehicle, start_ned=start,
        start_yaw_rad=math.radians(args.start_yaw), home=home, disturbances=disturbances,
        duration_s=args.duration, quiet=args.quiet, signing_key=_signing_key(args),
        startup=args.startup, estimator_warmup_s=args.estimator_warmup, estimate_noise=args.estimate_noise,
    )


def _signing_key(args):
    """--signing-key FILE -> 32-byte key or None; ValueError (one line, exit 2) for a loose or unreadable file."""
    if getattr(args, "signing_key", None) is None:
        return None
    from sim.wire.signing import load_key

    return load_key(args.signing_key, "--signing-key")


def _disturbances(args):
    wall = args.wall_accel and args.wall_accel > 0
    any_set = wall or args.random_accel > 0 or args.wind is not None or args.drag > 0
    for name in ("wall_accel", "wall_decay", "random_accel", "drag"):
        val = getattr(args, name)
        if not (math.isfinite(val) and val >= 0):
            raise ValueError(f"--{name.replace('_', '-')}: must be a finite number >= 0")
    for flag, value in (("--wall-point", args.wall_point), ("--wall-normal", args.wall_normal)):
        if value is not None:
            _vec3(value, flag)  # checked even when no pull uses it
    if wall and (args.wall_point is None or args.wall_normal is None or not args.wall_decay > 0):
        raise ValueError("--wall-accel: needs --wall-point N,E,D, --wall-normal N,E,D and --wall-decay L > 0")
    if not any_set:
        return None
    try:
        from sim.physics.disturbances import DisturbanceConfig
    except ImportError:
        raise ValueError("disturbance flags: sim.physics.disturbances is not available in this build") from None
    return DisturbanceConfig(
        wall_point_ned=_vec3(args.wall_point, "--wall-point") if args.wall_point else None,
        wall_normal_ned=_vec3(args.wall_normal, "--wall-normal") if args.wall_normal else None,
        wall_accel_max_mps2=args.wall_accel, wall_decay_m=args.wall_decay,
        random_accel_max_mps2=args.random_accel, random_hold_s=args.random_hold,
        wind_ned_mps=_vec3(args.wind, "--wind", 100.0, "m/s") if args.wind else None, drag_coeff=args.drag,
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    fleet = None
    try:
        cfg = config_from_args(args)
        from sim.truth import mqtt as mqtt_truth

        truth_cfg = mqtt_truth.config_from_args(args)  # None without --mqtt; ValueError (exit 2) without paho
        if getattr(args, "fleet", None) is not None:
            fleet = _build_fleet(args, cfg, truth_cfg)
        else:
            vehicle = _build_vehicle(args, cfg, truth_cfg)
    except OSError as exc:
        print(f"sim: error: cannot open a socket: {exc}; choose free ports (--udp-listen, --gcs-listen, --tcp) or "
              "another --instance", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"sim: error: {exc}", file=sys.stderr)
        return 2
    from sim.vehicle.process import install_signal_handlers

    if fleet is not None:
        install_signal_handlers(fleet)
        return fleet.run()
    install_signal_handlers(vehicle)
    return vehicle.run()


def _build_vehicle(args, cfg, truth_cfg):
    """One vehicle, with its --truth-log and --mqtt outputs."""
    from sim.truth import mqtt as mqtt_truth
    from sim.vehicle.vehicle import Vehicle

    vehicle = Vehicle(cfg)
    if getattr(args, "truth_log", None):
        from sim.truth.csv_log import TruthLog

        try:
            vehicle.truth_log = TruthLog(args.truth_log)
        except OSError as exc:
            vehicle.close()
            raise ValueError(f"--truth-log {args.truth_log}: cannot write ({exc.strerror}); give a writable "
                             "path") from None
    if truth_cfg is not None:
        vehicle.truth = mqtt_truth.TruthPublisher(truth_cfg, log=mqtt_truth.stderr_log(cfg.quiet))
        vehicle.truth.start()
    return vehicle


def _build_fleet(args, cfg, truth_cfg):
    """--fleet N: the N vehicles of one process (sim/vehicle/fleet.py); ValueError / OSError as for one vehicle."""
    if truth_cfg is not None or getattr(args, "truth_log", None):
        raise ValueError("--fleet: not with --mqtt or --truth-log (one vehicle's outputs); run one process per "
                         "vehicle for those")
    from sim.vehicle.fleet import Fleet, fleet_configs

    return Fleet(fleet_configs(cfg, args.fleet))


if __name__ == "__main__":
    sys.exit(main())
