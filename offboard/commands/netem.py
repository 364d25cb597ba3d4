"""`offboard netem`: a UDP fault-injection proxy between two endpoints (see offboard/netem/proxy.py).

Example, between the simulator (sends to 127.0.0.1:14541) and the agent (listens on 14540):

    offboard netem --listen 127.0.0.1:14541 --target 127.0.0.1:14540 \\
        --loss 10% --delay 20ms --jitter 10ms --partition 30:2 --seed 1 --duration 120
    python -m sim --udp-remote 127.0.0.1:14541 ...      offboard fly --connect udpin:127.0.0.1:14540 ...

The common flags apply to both directions; --forward/--reverse SPEC override them for one direction,
SPEC being comma-separated key=value with the same names as the flags
(loss, delay, jitter, duplicate, reorder, reorder-delay, corrupt, corrupt-bits, partition, partition-every),
or "clean" for no impairment; e.g. --reverse "loss=0,delay=5ms" or --forward "partition=1:0.5,partition=4:1".
Probabilities as 0.1 or 10%; times in seconds, or with a unit: 20ms, 1.5s, 500us.
Prints "netem ready: ..." when listening and the counters of both directions at exit
(--duration passed, SIGINT or SIGTERM).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import signal
import sys

from offboard.errors import ConfigError
from offboard.netem.model import DIRECTIONS, Impairment, parse_hostport
from offboard.netem.proxy import UdpProxy

MAX_TIME_S = 86400  # delays, jitters, partition starts and lengths: at most a day


def add_netem_flags(p, where: str) -> None:
    """--netem-loss/--netem-delay/--netem-jitter on another command (demo, montecarlo): fly through this proxy,
    in that command's process, with the same impairment each way."""
    p.add_argument("--netem-loss", default=None, metavar="P",
                   help=f"{where}: fly through offboard netem (in this process) dropping this share of the "
                        "datagrams each way (0.1 or 10%%)")
    p.add_argument("--netem-delay", default=None, metavar="S",
                   help=f"{where}: netem's one-way delay each way (0.02 or 20ms)")
    p.add_argument("--netem-jitter", default=None, metavar="S",
                   help=f"{where}: netem's delay is uniform in delay +- this (0.01 or 10ms; it reorders too)")


def netem_from_args(args) -> Impairment | None:
    """The Impairment of --netem-loss/--netem-delay/--netem-jitter (each way), or None when none is given."""
    loss, delay, jitter = (getattr(args, k, None) for k in ("netem_loss", "netem_delay", "netem_jitter"))
    if loss is None and delay is None and jitter is None:
        return None
    return Impairment(loss=parse_probability(loss, "--netem-loss") if loss is not None else 0.0,
                      delay_s=parse_seconds(delay, "--netem-delay") if delay is not None else 0.0,
                      jitter_s=parse_seconds(jitter, "--netem-jitter") if jitter is not None else 0.0)


def parse_probability(text: str, what: str = "probability") -> float:
    t = str(text).strip()
    try:
        v = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not a probability; write 0.1 or 10%") from None
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{what}: {text!r} must be in [0, 1] (or 0%..100%)")
    return v


def parse_seconds(text: str, what: str = "time") -> float:
    t = str(text).strip().lower()
    scale = 1.0
    for suffix, s in (("ms", 1e-3), ("us", 1e-6), ("s", 1.0)):
        if t.endswith(suffix):
            t, scale = t[: -len(suffix)], s
            break
    try:
        v = float(t) * scale
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not a time; write 0.02, 20ms or 1.5s") from None
    if not (math.isfinite(v) and 0 <= v <= MAX_TIME_S):
        raise ConfigError(f"{what}: {text!r} must be a time in [0, {MAX_TIME_S}] s")
    return v


def parse_partition(text: str, what: str = "--partition") -> tuple[float, float]:
    """'START:LENGTH' (seconds from start) -> (start_s, end_s)."""
    start, sep, length = str(text).partition(":")
    if not sep:
        raise ConfigError(f"{what}: {text!r} must be START:LENGTH in seconds, e.g. 30:2 or 1.5s:500ms")
    a, n = parse_seconds(start, what), parse_seconds(length, what)
    if n <= 0:
        raise ConfigError(f"{what}: {text!r} has no length; LENGTH must be > 0")
    return a, a + n


_KEYS = {
    "loss": ("loss", parse_probability),
    "delay": ("delay_s", parse_seconds),
    "jitter": ("jitter_s", parse_seconds),
    "duplicate": ("duplicate", parse_probability),
    "reorder": ("reorder", parse_probability),
    "reorder-delay": ("reorder_delay_s", parse_seconds),
    "corrupt": ("corrupt", parse_probability),
    "corrupt-bits": ("corrupt_bits", None),
    "partition-every": ("partition_every_s", parse_seconds),
}


def parse_spec(spec: str, base: dict, what: str) -> dict:
    """Apply a 'key=value,...' direction spec on top of base (a dict of Impairment fields)."""
    fields = dict(base)
    if spec.strip().lower() in ("clean", "none"):
        return {}
    partitions = None
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip().lower().replace("_", "-")
        if not sep:
            raise ConfigError(f"{what}: {item!r} must be key=value (keys: {', '.join([*_KEYS, 'partition'])})")
        if key == "partition":
            partitions = (partitions or []) + [parse_partition(value, f"{what} partition")]
        elif key == "corrupt-bits":
            try:
                fields["corrupt_bits"] = int(value)
            except ValueError:
                raise ConfigError(f"{what}: corrupt-bits={value!r} must be an integer 1..64") from None
        elif key in _KEYS:
            name, conv = _KEYS[key]
            assert conv is not None  # only corrupt-bits has none, parsed above
            fields[name] = conv(value, f"{what} {key}")
        else:
            raise ConfigError(f"{what}: unknown key {key!r}; use {', '.join([*_KEYS, 'partition'])}")
    if partitions is not None:
        fields["partitions"] = tuple(partitions)
    return fields


def impairments_from_args(args: argparse.Namespace) -> dict[str, Impairment]:
    base: dict = {}
    for key, (name, conv) in _KEYS.items():  # the flags carry the same names as the SPEC keys
        value = getattr(args, key.replace("-", "_"))
        if value is not None:
            base[name] = value if conv is None else conv(value, f"--{key}")  # corrupt-bits: argparse int
    if args.partition:
        base["partitions"] = tuple(parse_partition(p) for p in args.partition)
    out = {}
    for d in DIRECTIONS:
        spec = getattr(args, d)
        fields = parse_spec(spec, base, f"--{d}") if spec else base
        out[d] = Impairment(**fields)
    return out


def add_parser(subparsers) -> None:
    from offboard.commands.checks import integer, seconds

    p = subparsers.add_parser(
        "netem", help="UDP fault-injection proxy (loss, delay, duplication, reordering, corruption, partitions)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", required=True, metavar="HOST:PORT", help="where clients send (loopback)")
    p.add_argument("--target", required=True, metavar="HOST:PORT", help="where datagrams are forwarded (loopback)")
    g = p.add_argument_group("impairments (both directions; override one with --forward/--reverse)")
    g.add_argument("--loss", metavar="P", help="drop probability, e.g. 0.1 or 10%%")
    g.add_argument("--delay", metavar="T", help="added one-way delay, e.g. 20ms")
    g.add_argument("--jitter", metavar="T", help="delay uniform in [delay - jitter, delay + jitter], e.g. 10ms")
    g.add_argument("--duplicate", metavar="P", help="probability of sending a datagram twice")
    g.add_argument("--reorder", metavar="P", help="probability of holding a datagram back by --reorder-delay")
    g.add_argument("--reorder-delay", metavar="T", help="extra delay of a reordered datagram (default 20ms)")
    g.add_argument("--corrupt", metavar="P", help="probability of flipping --corrupt-bits random bits")
    g.add_argument("--corrupt-bits", metavar="N", type=integer(1, 64, what="a number of bits"),
                   help="bits flipped per corrupted datagram (default 1)")
    g.add_argument("--partition", metavar="START:LENGTH", action="append", default=[],
                   help="drop everything from START for LENGTH seconds after start (repeatable)")
    g.add_argument("--partition-every", metavar="T", help="repeat the --partition windows with this period")
    g.add_argument("--forward", metavar="SPEC", help="client->target overrides: key=value,... or 'clean'")
    g.add_argument("--reverse", metavar="SPEC", help="target->client overrides: key=value,... or 'clean'")
    p.add_argument("--seed", type=integer(0, 2**31 - 1, what="a seed"), default=0,
                   help="random seed (default 0)")
    p.add_argument("--duration", metavar="S", type=seconds(0, 86400 * 365, lo_open=True), default=None,
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow non-loopback --listen/--target addresses (off by default)")
    p.add_argument("--max-clients", type=integer(1, 65536, what="a number of clients"), default=16,
                   help="distinct client addresses kept (default 16)")
    p.add_argument("--json", action="store_true", help="print the final counters as one JSON line")
    p.set_defaults(func=run)


async def _serve(proxy: UdpProxy, duration_s: float | None, as_json: bool) -> None:
    await proxy.start()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, proxy.request_stop)
        except (NotImplementedError, RuntimeError):
            pass
    host, port = proxy.listen_address
    imp = proxy.impairments
    print(f"netem ready: listening on {host}:{port}, forwarding to {proxy.target[0]}:{proxy.target[1]}; "
          f"forward [{imp['forward'].describe()}]; reverse [{imp['reverse'].describe()}]; seed {proxy.seed}"
          + (f"; duration {duration_s:g} s" if duration_s is not None else ""), flush=True)
    await proxy.run(duration_s)
    if as_json:
        print(json.dumps({"elapsed_s": round(proxy.elapsed_s(), 3),
                          **{d: proxy.counters[d].as_dict() for d in DIRECTIONS}}), flush=True)
    else:
        print(proxy.report(), flush=True)


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError("--duration: must be a positive number of seconds")
    imps = impairments_from_args(args)
    proxy = UdpProxy(parse_hostport(args.listen, "--listen"), parse_hostport(args.target, "--target"),
                     forward=imps["forward"], reverse=imps["reverse"], seed=args.seed,
                     allow_remote=args.allow_remote, max_clients=args.max_clients)
    asyncio.run(_serve(proxy, args.duration, args.json))
    sys.stdout.flush()
    return 0
