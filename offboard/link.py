"""The MAVLink 2 link to one vehicle: asyncio transports with pymavlink's codec.

Connection strings (as PX4/ArduPilot tools spell them):
  udpin:HOST:PORT    listen on HOST:PORT, answer whoever sends (default udpin:0.0.0.0:14540, PX4 SITL offboard)
  udpout:HOST:PORT   send to HOST:PORT from an ephemeral port (a heartbeat goes out at once so we are heard)
  tcp:HOST:PORT      TCP client (ArduPilot SITL: tcp:127.0.0.1:5760)
  DEV,BAUD           serial device, e.g. /dev/ttyACM0,921600 (also serial:DEV:BAUD)

Every frame sent and received is written to the tlog (if one is given). Incoming bytes are parsed in the
transport callback; messages from the vehicle update ``link.vehicle`` (heartbeat mode, armed, landed state),
resolve pending COMMAND_ACKs, and are queued for the agent's reader task (``await link.recv()``).
Traffic that is corrupt or from another system is dropped and counted (``link.counters``).

Signing (``signing_key``, offboard/signing.py): every frame sent is MAVLink 2 signed; received frames with a
bad signature or a replayed/stale timestamp are dropped (``signing_dropped_*`` counters). With
``require_signing`` unsigned frames are dropped too, and an autopilot whose HEARTBEAT is unsigned or signed
with another key is refused by ``wait_heartbeat`` (LinkError, before anything is armed).

Link statistics (``link.stats``, a LinkStats; ``link.stats.as_dict()``):
  loss      from the MAVLink sequence numbers of the vehicle's frames, per (system, component), as pymavlink's
            mavfile counts ``mav_loss`` / ``mav_count``, except that a repeated number is a duplicate and a step
            back a late (reordered) frame, not 255 or 254 lost ones (mavfile counts those as losses)
  latency   one-way = RTT / 2 of our own TIMESYNC requests (tc1 = 0, ts1 = our clock), sent at
            ``timesync_probe_hz`` (0: none; the vehicle's own requests are answered regardless) and matched by
            ts1 in the vehicle's replies (tc1 = its clock, ns)
  clock     the vehicle's clock as a function of ours, fitted to the least delayed half of the recent round
            trips (vehicle time at the round trip's midpoint): ``vehicle_time_s()``; None while unknown or when
            the vehicle's clock does not run smoothly against ours (a lockstep vehicle holds it)
"""

from __future__ import annotations

import asyncio
import collections
import errno
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # mavutil's connections frame MAVLink 2; before mavutil is imported

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.errors import ConfigError, TubeflightError  # noqa: E402
from offboard.statustext import StatusTextAssembler  # noqa: E402

TYPE_MASK_ACCEL = 0x0C3F  # ignore position, velocity, yaw, yaw rate: acceleration-only setpoint
TYPE_MASK_POSITION = 0x0DF8  # ignore velocity, acceleration, yaw, yaw rate: position-only setpoint

# Flight modes are pymavlink's: PX4 name -> (base_mode, main, sub) in mavutil.px4_map and the reverse in
# mavutil.interpret_px4_mode (custom_mode = main << 16 | sub << 24); ArduCopter custom_mode -> name in
# mavutil.mode_mapping_acm. PX4's AUTO.LOITER is called HOLD here, as PX4 and QGroundControl show it.
PX4_HOLD = "LOITER"
ARDUCOPTER_MODES = {name: number for number, name in mavutil.mode_mapping_acm.items()}  # name -> custom_mode


def px4_mode(name: str) -> tuple[int, int] | None:
    """(main, sub) of a PX4 mode name (HOLD for AUTO.LOITER), None when pymavlink does not know it."""
    m = mavutil.px4_map.get(PX4_HOLD if name == "HOLD" else name)
    return None if m is None else (m[1], m[2])


class LinkError(TubeflightError, RuntimeError):
    """The link could not do what was asked (no heartbeat, command rejected or unanswered)."""


class CommandRejected(LinkError):
    def __init__(self, command: int, result: int):
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] else str(command)
        rname = mavlink.enums["MAV_RESULT"][result].name if result in mavlink.enums["MAV_RESULT"] else str(result)
        super().__init__(f"{name} rejected by the vehicle: {rname}")
        self.command, self.result = command, result


def px4_mode_name(custom_mode: int, base_mode: int = 0) -> str:
    """A PX4 heartbeat's mode name (pymavlink's, HOLD for AUTO.LOITER); "PX4(main,sub)" when unknown."""
    name = mavutil.interpret_px4_mode(base_mode, custom_mode)
    if name == "UNKNOWN":
        return f"PX4({(custom_mode >> 16) & 0xFF},{(custom_mode >> 24) & 0xFF})"
    return "HOLD" if name == PX4_HOLD else name


@dataclass
class VehicleStatus:
    """What the link knows of the vehicle from its own messages."""

    system: int = 0
    component: int = 1
    autopilot: str = ""            # "px4" | "ardupilot" | "other"
    custom_mode: int = -1
    base_mode: int = 0
    armed: bool = False
    mode: str = ""
    landed_state: int = 0          # MAV_LANDED_STATE (0 undefined, 1 on ground, 2 in air, 3 taking off, 4 landing)
    heartbeat_wall_s: float = 0.0
    system_status: int = -1        # HEARTBEAT MAV_STATE (PX4: UNINIT until its pre-flight checks pass)
    statustext: collections.deque = field(default_factory=lambda: collections.deque(maxlen=50))  # complete texts
    texts: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))  # (wall s, Text)
    text_count: int = 0            # complete texts so far (texts keeps the newest 200)
    vehicle_ms: int = -1           # newest vehicle time seen (time_boot_ms of any message, TIMESYNC ts1)
    estimator_flags: int | None = None   # ESTIMATOR_STATUS.flags (PX4)
    ekf_flags: int | None = None         # EKF_STATUS_REPORT.flags (ArduPilot)
    sensors_health: int | None = None    # SYS_STATUS onboard_control_sensors_health / _present / _enabled
    sensors_present: int | None = None
    sensors_enabled: int | None = None
    home_seen: bool = False              # HOME_POSITION received
    origin_seen: bool = False            # GPS_GLOBAL_ORIGIN received (ArduPilot: the EKF origin is set)

    def is_offboard(self) -> bool:
        """PX4: OFFBOARD main mode; ArduPilot: GUIDED."""
        if self.autopilot == "ardupilot":
            return self.custom_mode == ARDUCOPTER_MODES["GUIDED"]
        return ((self.custom_mode >> 16) & 0xFF) == mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD


def parse_url(url: str) -> tuple[str, str, int]:
    """A connection string -> (kind, host-or-device, port-or-baud). Raises ConfigError when malformed."""
    u = url.strip()
    hint = "use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or DEV,BAUD"
    if "," in u and not u.startswith(("udp", "tcp")):
        dev, _, baud = u.rpartition(",")
        if dev.startswith("serial:"):
            dev = dev[len("serial:"):]
        try:
            return "serial", dev, int(baud)
        except ValueError:
            raise ConfigError(f"--connect: bad baud rate in {url!r}; {hint}") from None
    kind, sep, rest = u.partition(":")
    if not sep:
        raise ConfigError(f"--connect: {url!r} is not a connection string; {hint}")
    if kind == "serial":
        dev, _, baud = rest.rpartition(":")
        try:
            return "serial", dev, int(baud)
        except ValueError:
            raise ConfigError(f"--connect: bad baud rate in {url!r}; {hint}") from None
    if kind == "udp":
        kind = "udpin"
    if kind not in ("udpin", "udpout", "tcp"):
        raise ConfigError(f"--connect: unknown scheme {kind!r} in {url!r}; {hint}")
    host, _, port = rest.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(f"--connect: bad port in {url!r}; {hint}") from None
    if not host or not 0 < p < 65536:
        raise ConfigError(f"--connect: need HOST:PORT in {url!r}; {hint}")
    return kind, host, p


class _Wire:
    """The file-like object pymavlink's codec writes packed frames to: sends, and logs to the tlog."""

    __slots__ = ("link",)

    def __init__(self, link: Link):
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link._write(buf)


class LinkStats:
    """Loss, duplicates and reordering from the vehicle's sequence numbers; TIMESYNC round trips; the clock
    map (see the module docstring). All times from ``time.perf_counter_ns`` on our side."""

    PROBE_WINDOW = 32          # round trips kept for the clock map
    PROBE_EXPIRY_NS = 5_000_000_000  # a request unanswered this long is counted lost
    CLOCK_TOLERANCE_S = 0.025  # the clock fit's largest residual (vehicle s) for the map to be trusted

    def __init__(self):
        self.components: dict = {}   # (system, component) -> [last seq, received, lost, duplicates, reordered]
        self.rtt_ns = []             # every round trip of the flight (ns)
        self.probes_sent = 0
        self.probes_lost = 0
        self._pending: dict = {}     # ts1 sent -> perf_counter_ns when sent
        self._clock = collections.deque(maxlen=self.PROBE_WINDOW)  # (mid perf ns, vehicle ns, rtt ns)
        self._fit = None             # (rate, ref local ns, vehicle ns at ref, max residual s) or None
        self._fit_n = -1

    # ------------------------------------------------------------------ sequence numbers
    def frame(self, system: int, component: int, seq: int) -> None:
        c = self.components.get((system, component))
        if c is None:
            self.components[(system, component)] = [seq, 1, 0, 0, 0]
            return
        c[1] += 1
        gap = (seq - c[0] - 1) % 256
        if seq == c[0]:
            c[3] += 1              # the same frame again (a duplicating link)
        elif gap >= 128:
            c[4] += 1              # a step back: a late frame, already counted lost when the gap opened
            c[2] = max(0, c[2] - 1)
        else:
            c[2] += gap
            c[0] = seq

    def loss(self) -> tuple[int, int]:
        """(frames received, frames lost) over all the vehicle's components."""
        return (sum(c[1] for c in self.components.values()), sum(c[2] for c in self.components.values()))

    # ------------------------------------------------------------------ TIMESYNC round trips
    def probe_sent(self, ts1: int, tx_ns: int) -> None:
        self.probes_sent += 1
        self._pending[ts1] = tx_ns
        old = [k for k, t in self._pending.items() if tx_ns - t > self.PROBE_EXPIRY_NS]
        for k in old:
            del self._pending[k]
            self.probes_lost += 1

    def probe_reply(self, ts1: int, tc1: int, rx_ns: int) -> bool:
        """A TIMESYNC reply (tc1 != 0): True if it answered one of our requests."""
        tx_ns = self._pending.pop(ts1, None)
        if tx_ns is None or rx_ns < tx_ns:
            return False
        rtt = rx_ns - tx_ns
        self.rtt_ns.append(rtt)
        self._clock.append(((tx_ns + rx_ns) // 2, int(tc1), rtt))
        return True

    def one_way_s(self, recent: int = 16) -> float | None:
        """The one-way latency now: the median RTT / 2 of the last ``recent`` round trips (s), None if none."""
        r = sorted(self.rtt_ns[-recent:])
        return None if not r else r[len(r) // 2] / 2e9

    def latency_ms(self) -> dict:
        r = sorted(self.rtt_ns)
        if not r:
            return {"samples": 0, "p50": None, "p99": None, "max": None}

        def pct(q):
            return r[min(len(r) - 1, int(round(q * (len(r) - 1))))] / 2e6
        return {"samples": len(r), "p50": pct(0.5), "p99": pct(0.99), "max": r[-1] / 2e6}

    def _clock_fit(self):
        if self._fit_n == len(self.rtt_ns):
            return self._fit
        self._fit_n = len(self.rtt_ns)
        self._fit = None
        best = sorted(self._clock, key=lambda c: c[2])[:max(3, len(self._clock) // 2)]
        if len(best) < 3:
            return None
        L = [c[0] for c in best]
        V = [c[1] for c in best]
        l0, v0 = L[-1], V[-1]
        x = [(a - l0) / 1e9 for a in L]
        y = [(b - v0) / 1e9 for b in V]
        n = len(x)
        mx, my = sum(x) / n, sum(y) / n
        sxx = sum((a - mx) ** 2 for a in x)
        if sxx < 0.25:  # less than ~1 s of spread: a real-time clock assumed
            rate = 1.0
        else:
            rate = sum((a - mx) * (b - my) for a, b in zip(x, y, strict=True)) / sxx
        icept = my - rate * mx
        resid = max(abs(b - (icept + rate * a)) for a, b in zip(x, y, strict=True))
        if not (rate > 0 and math.isfinite(rate)):
            return None
        self._fit = (rate, l0, v0 + icept * 1e9, resid)
        return self._fit

    def vehicle_time_s(self, at_ns: int | None = None) -> float | None:
        """The vehicle's clock (s) at our perf_counter_ns ``at_ns`` (default now), or None (see the module
        docstring)."""
        fit = self._clock_fit()
        if fit is None or fit[3] > self.CLOCK_TOLERANCE_S:
            return None
        rate, l0, v_at_l0, _ = fit
        at = time.perf_counter_ns() if at_ns is None else at_ns
        return (v_at_l0 + rate * (at - l0)) / 1e9

    def clock_rate(self) -> float | None:
        fit = self._clock_fit()
        return None if fit is None else fit[0]

    def as_dict(self) -> dict:
        received, lost = self.loss()
        fit = self._clock_fit()
        return {
            "mavlink_received": received, "mavlink_lost": lost,
            "loss_fraction": lost / (received + lost) if received + lost else None,
            "duplicates": sum(c[3] for c in self.components.values()),
            "reordered": sum(c[4] for c in self.components.values()),
            "per_component": {f"{s}/{c}": {"received": v[1], "lost": v[2]}
                              for (s, c), v in sorted(self.components.items())},
            "latency_ms": self.latency_ms(),
            "timesync_probes": {"sent": self.probes_sent, "answered": len(self.rtt_ns),
                                "unanswered": self.probes_sent - len(self.rtt_ns)},
            "clock": None if fit is None else {"rate": fit[0], "max_residual_s": fit[3],
                                                "trusted": fit[3] <= self.CLOCK_TOLERANCE_S},
        }


# udpin: seconds of silence from the vehicle's address after which another address may take over as the
# vehicle (a restarted vehicle or a re-routed radio link); until then other addresses are dropped.
PEER_TAKEOVER_SILENCE_S = 2.0

class _Udp(asyncio.DatagramProtocol):
    def __init__(self, link):
        self.link = link

    def datagram_received(self, data, addr):
        link = self.link
        now = time.monotonic()
        if not link._fixed_peer and link._peer is not None and addr != link._peer \
                and now - link._peer_rx_s < PEER_TAKEOVER_SILENCE_S:
            # udpin: once the vehicle's address is known, frames from any other address are not the vehicle's,
            # whatever ids they claim (a spoofed HEARTBEAT must not end a flight); counted, dropped
            link.counters["other_address"] += 1
            return
        if link._on_bytes(data) and not link._fixed_peer and link._peer != addr:
            # udpin: answer the address the vehicle's frames come from (never an address that only sent junk
            # or another system's traffic); a new address takes over only after the old one fell silent
            first = link._peer is None
            link._peer = addr
            if first:
                link.send_heartbeat()  # be known to the vehicle at once
        if addr == link._peer:
            link._peer_rx_s = now

    def error_received(self, exc):
        self.link.counters["io_errors"] += 1


class _Tcp(asyncio.Protocol):
    def __init__(self, link):
        self.link = link

    def data_received(self, data):
        self.link._on_bytes(data)

    def connection_lost(self, exc):
        self.link.closed_by_peer = True
        self.link._queue.put_nowait(None)


class Link:
    """One MAVLink 2 connection to one vehicle (system found from its autopilot heartbeat, component 1)."""

    def __init__(self, url: str = "udpin:0.0.0.0:14540", *, tlog=None, source_system: int = 255,
                 source_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER, heartbeat_hz: float = 1.0,
                 target_system: int | None = None, signing_key: bytes | None = None, require_signing: bool = False):
        self.url = url
        self.kind, self.host, self.port = parse_url(url)
        self.tlog = tlog
        self.mav = mavlink.MAVLink(_Wire(self), srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        if require_signing and signing_key is None:
            raise ConfigError("--require-signing: needs the key; give --signing-key FILE")
        self.signing = None  # offboard.signing.SigningGuard when a key is given
        self.signing_refusal = ""  # why the vehicle was refused (unsigned / other key), for wait_heartbeat
        if signing_key is not None:
            from offboard.signing import SigningGuard

            self.signing = SigningGuard(signing_key, require_signing=require_signing)
            self.signing.attach(self.mav, link_id=0)
        self.vehicle = VehicleStatus()
        self.target_system = target_system  # None: the first autopilot heard (component 1)
        self.counters: collections.Counter[str] = collections.Counter()
        self.heartbeat_hz = heartbeat_hz
        self.connect_wait_s = 0.0  # tcp: keep trying a refused connection this long (wall s)
        self.closed_by_peer = False
        self.last_tx_ns = 0  # perf_counter_ns when the last frame was handed to the transport
        # defer_commands: COMMAND_LONGs wait for flush_deferred() (the agent calls it right before each
        # boundary answer, so a lockstep vehicle takes them at a boundary: reproducible runs), or at most
        # defer_max_s of wall time.
        self.defer_commands = False
        self.defer_max_s = 0.2
        self._deferred: list = []
        self._deferred_timer: asyncio.TimerHandle | None = None
        self._queue: asyncio.Queue = asyncio.Queue()
        self._transport: Any = None  # an asyncio.DatagramTransport (udp) or an asyncio.Transport (tcp)
        self._peer: tuple[str, int] | None = None
        self._peer_rx_s = 0.0  # monotonic time of the last datagram from the udpin peer
        self._fixed_peer = False
        self._serial_fd: int | None = None
        self._acks: dict[int, asyncio.Future] = {}
        self._heartbeat_seen: asyncio.Event | None = None
        self._hb_task: asyncio.Task | None = None
        self._last_own_heartbeat = 0.0
        self._texts = StatusTextAssembler()
        self.stats = LinkStats()
        self.timesync_probe_hz = 0.0  # our own TIMESYNC requests for the latency and clock map (0: none)
        self._probe_task: asyncio.Task | None = None

    # ----------------------------------------------------------------- transport
    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._heartbeat_seen = asyncio.Event()
        if self.kind == "udpin":
            try:
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Udp(self), local_addr=(self.host, self.port))
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                from offboard.procs import port_in_use_message

                raise LinkError(f"cannot listen: {port_in_use_message('udp', self.host, self.port)}; stop it or "
                                "choose another port (udpin:HOST:PORT)") from None
        elif self.kind == "udpout":
            self._peer = (self.host, self.port)
            self._fixed_peer = True
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), remote_addr=(self.host, self.port))
        elif self.kind == "tcp":
            deadline = time.monotonic() + self.connect_wait_s  # a SITL started just before may not listen yet
            while True:
                try:
                    self._transport, _ = await loop.create_connection(lambda: _Tcp(self), self.host, self.port)
                    break
                except OSError as exc:
                    if exc.errno != errno.ECONNREFUSED or time.monotonic() >= deadline:
                        raise LinkError(f"cannot connect to {self.url}: {exc}; is the vehicle/SITL running?") from None
                    await asyncio.sleep(0.25)
        else:
            self._open_serial(loop)
        self._hb_task = asyncio.create_task(self._heartbeat_loop(), name="link-heartbeat")
        self._probe_task = asyncio.create_task(self._probe_loop(), name="link-timesync-probe")
        if self.kind in ("udpout", "tcp", "serial"):
            self.send_heartbeat()

    def _open_serial(self, loop) -> None:
        import termios
        import tty

        try:
            fd = os.open(self.host, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkError(f"cannot open serial device {self.host}: {exc}") from None
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        speed = getattr(termios, f"B{self.port}", None)
        if speed is None:
            os.close(fd)
            raise ConfigError(f"--connect: unsupported baud rate {self.port}")
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        self._serial_fd = fd

        def readable():
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                return
            except OSError:
                self.counters["io_errors"] += 1
                return
            self._on_bytes(data)

        loop.add_reader(fd, readable)

    async def close(self) -> None:
        self.defer_commands = False
        self.flush_deferred()
        if self._hb_task is not None:
            self._hb_task.cancel()
            try:
                await self._hb_task
            except asyncio.CancelledError:
                pass
            self._hb_task = None
        if self._probe_task is not None:
            self._probe_task.cancel()
            await asyncio.gather(self._probe_task, return_exceptions=True)
            self._probe_task = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._serial_fd is not None:
            asyncio.get_running_loop().remove_reader(self._serial_fd)
            os.close(self._serial_fd)
            self._serial_fd = None
        if self.tlog is not None:
            self.tlog.flush()

    async def __aenter__(self):
        await self.open()
        return self

    async def __aexit__(self, *exc):
        await self.close()

    def _write(self, buf: bytes) -> None:
        """Send one packed frame; the tlog gets exactly the frames that went out."""
        if self.kind in ("udpin", "udpout"):
            if self._peer is None or self._transport is None:
                self.counters["unsent_no_peer"] += 1
                return
            self.last_tx_ns = time.perf_counter_ns()  # the frame is handed to the kernel now
            self._transport.sendto(buf, self._peer)
        elif self.kind == "tcp":
            if self._transport is None or self._transport.is_closing():
                self.counters["unsent_closed"] += 1
                return
            self.last_tx_ns = time.perf_counter_ns()
            self._transport.write(buf)
        else:
            try:
                self.last_tx_ns = time.perf_counter_ns()
                if self._serial_fd is None:  # closed: counted like a failed write
                    raise OSError("the serial port is closed")
                os.write(self._serial_fd, buf)
            except (OSError, TypeError):
                self.counters["io_errors"] += 1
                return
        if self.tlog is not None:
            self.tlog.write(buf)
        self.counters["sent"] += 1

    # ------------------------------------------------------------------ receive
    def _on_bytes(self, data: bytes) -> bool:
        """Parse, log and dispatch incoming bytes; True if they carried a frame from the vehicle."""
        rx_ns = time.perf_counter_ns()
        try:
            msgs = self.mav.parse_buffer(data)
        except Exception:  # the codec's own errors on garbage: drop, count
            self.counters["bad_data"] += 1
            return False
        if not msgs:
            return False
        from_vehicle = False
        now = time.time()
        tlog = self.tlog
        for m in msgs:
            if m._type == "BAD_DATA":
                if self.signing is not None and m.reason == "Invalid signature":
                    self._signing_drop(m.data)
                else:
                    self.counters["bad_data"] += 1
                continue
            if tlog is not None:
                tlog.write(m.get_msgbuf(), now)
            m._rx_ns = rx_ns  # arrival (perf_counter_ns) of the datagram/bytes that carried it
            src = m._header.srcSystem
            v = self.vehicle
            if v.system and src != v.system:
                self.counters["other_system"] += 1
                continue
            if v.system:
                self.stats.frame(src, m._header.srcComponent, m._header.seq)
            t = m._type
            if t == "HEARTBEAT":
                if m._header.srcComponent != 1 or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                    continue
                if not v.system:
                    if self.target_system is not None and src != self.target_system:
                        self.counters["other_system"] += 1
                        continue
                    v.system = src
                    v.component = m._header.srcComponent
                    v.autopilot = {mavlink.MAV_AUTOPILOT_PX4: "px4",
                                   mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(m.autopilot, "other")
                v.custom_mode = m.custom_mode
                v.base_mode = m.base_mode
                v.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                v.mode = (mavutil.mode_mapping_acm.get(m.custom_mode, f"MODE{m.custom_mode}")
                          if v.autopilot == "ardupilot" else px4_mode_name(m.custom_mode, m.base_mode))
                v.system_status = m.system_status
                v.heartbeat_wall_s = time.monotonic()
                assert self._heartbeat_seen is not None  # made by open(), before any frame arrives
                self._heartbeat_seen.set()
            elif not v.system:
                self.counters["before_heartbeat"] += 1
                continue
            elif t == "COMMAND_ACK":
                if m.target_system not in (0, self.mav.srcSystem):
                    self.counters["ack_for_other"] += 1
                    continue
                fut = self._acks.get(m.command)
                if fut is not None and not fut.done() and m.result != mavlink.MAV_RESULT_IN_PROGRESS:
                    fut.set_result(m.result)
            elif t == "EXTENDED_SYS_STATE":
                v.landed_state = m.landed_state
            elif t == "STATUSTEXT":
                for txt in self._texts.feed(m.severity, m.text, getattr(m, "id", 0), getattr(m, "chunk_seq", 0)):
                    v.statustext.append(txt.text)
                    v.texts.append((time.monotonic(), txt))
                    v.text_count += 1
            elif t == "TIMESYNC":
                if m.tc1 == 0 and m.ts1 > 0:
                    self._vehicle_time(int(m.ts1 // 1_000_000))
                elif m.tc1 != 0 and self.stats.probe_reply(int(m.ts1), int(m.tc1), rx_ns):
                    self.counters["timesync_probe_replies"] += 1
            elif t == "ESTIMATOR_STATUS":
                v.estimator_flags = int(m.flags)
            elif t == "EKF_STATUS_REPORT":
                v.ekf_flags = int(m.flags)
            elif t == "SYS_STATUS":
                v.sensors_health, v.sensors_present, v.sensors_enabled = (
                    int(m.onboard_control_sensors_health), int(m.onboard_control_sensors_present),
                    int(m.onboard_control_sensors_enabled))
            elif t == "HOME_POSITION":
                v.home_seen = True
            elif t == "GPS_GLOBAL_ORIGIN":
                v.origin_seen = True
            tb = getattr(m, "time_boot_ms", None)
            if tb is not None:
                self._vehicle_time(int(tb))
            self.counters["received"] += 1
            from_vehicle = True
            self._queue.put_nowait(m)
        return from_vehicle

    def _vehicle_time(self, ms: int) -> None:
        v = self.vehicle
        if ms > v.vehicle_ms or v.vehicle_ms - ms > 10_000:  # newer, or the vehicle rebooted
            v.vehicle_ms = ms

    def expire_texts(self) -> None:
        """Complete the STATUSTEXTs whose last chunk never came (call now and then)."""
        v = self.vehicle
        for txt in self._texts.expire():
            v.statustext.append(txt.text)
            v.texts.append((time.monotonic(), txt))
            v.text_count += 1

    def _signing_drop(self, frame) -> None:
        """A frame the signing guard dropped: count it; an autopilot heartbeat refused -> refuse the vehicle."""
        guard = self.signing
        assert guard is not None  # only the guard calls this
        for k, n in guard.counters().items():
            if k.startswith("signing_dropped"):
                self.counters[k] = n
        if len(frame) < 10 or frame[0] != mavlink.PROTOCOL_MARKER_V2:
            return
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        src, comp = frame[5], frame[6]
        if msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT or comp != 1 or self.vehicle.system:
            return
        if self.target_system is not None and src != self.target_system:
            return
        why = {"unsigned": "sends unsigned frames", "bad_signature": "signs with another key",
               "replay": "sends replayed or stale signed frames"}.get(guard.last_drop, "fails the signature check")
        self.signing_refusal = (f"the autopilot (system {src}) {why}; refusing it with --require-signing: give the "
                                "vehicle the same --signing-key, or drop --require-signing"
                                if why.startswith("sends unsigned")
                                else f"the autopilot (system {src}) {why}; give both sides the same --signing-key")
        if self._heartbeat_seen is not None:
            self._heartbeat_seen.set()

    async def recv(self):
        """The next message from the vehicle (None when a stream connection closed)."""
        return await self._queue.get()

    def recv_nowait(self):
        """The next queued message or None when the queue is empty (for draining bursts)."""
        try:
            return self._queue.get_nowait()
        except asyncio.QueueEmpty:
            return None

    async def wait_heartbeat(self, timeout_s: float = 10.0) -> VehicleStatus:
        """Wait for a heartbeat from an autopilot (component 1); detects PX4 or ArduPilot from it."""
        try:
            assert self._heartbeat_seen is not None, "open() the link first"
            async with asyncio.timeout(timeout_s):  # not wait_for: it can lose a cancellation (3.11)
                await self._heartbeat_seen.wait()
        except TimeoutError:
            if self.signing_refusal:
                raise LinkError(self.signing_refusal) from None
            raise LinkError(f"no autopilot heartbeat on {self.url} within {timeout_s:g} s; "
                            "check the connection string and that the vehicle is running") from None
        if not self.vehicle.system and self.signing_refusal:
            raise LinkError(self.signing_refusal)
        return self.vehicle

    # --------------------------------------------------------------------- send
    def send(self, msg) -> None:
        self.mav.send(msg)

    def send_heartbeat(self) -> None:
        self._last_own_heartbeat = time.monotonic()
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_hz
        while True:
            await asyncio.sleep(max(0.0, self._last_own_heartbeat + period - time.monotonic()))
            if time.monotonic() - self._last_own_heartbeat >= period * 0.999:
                self.send_heartbeat()

    def send_timesync_probe(self) -> None:
        """Our own TIMESYNC request (tc1 = 0, ts1 = our monotonic clock, ns): the vehicle's reply gives one round
        trip (LinkStats)."""
        ts1 = max(1, time.monotonic_ns())
        self.mav.send(mavlink.MAVLink_timesync_message(0, ts1))
        self.stats.probe_sent(ts1, self.last_tx_ns)

    async def _probe_loop(self) -> None:
        while True:
            hz = self.timesync_probe_hz
            if not (hz and hz > 0):
                await asyncio.sleep(0.2)
                continue
            await asyncio.sleep(1.0 / hz)
            if self.vehicle.system and (self._peer is not None or self.kind not in ("udpin", "udpout")):
                self.send_timesync_probe()

    def vehicle_time_s(self) -> float | None:
        """The vehicle's clock now (s), from the TIMESYNC round trips; None while unknown."""
        return self.stats.vehicle_time_s()

    def send_accel_setpoint(self, time_boot_ms: int, accel_ned) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 0x0C3F: a kinematic NED acceleration.
        A non-finite acceleration is never sent (counted ``setpoints_refused_nonfinite``; the agent's own
        _safe_accel already makes every command finite and inside U)."""
        if not all(math.isfinite(float(a)) for a in accel_ned[:3]):
            self.counters["setpoints_refused_nonfinite"] += 1
            return
        v = self.vehicle
        self.mav.send(mavlink.MAVLink_set_position_target_local_ned_message(
            int(time_boot_ms) & 0xFFFFFFFF, v.system, v.component, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCEL,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(accel_ned[0]), float(accel_ned[1]), float(accel_ned[2]), 0.0, 0.0))

    def send_position_setpoint(self, time_boot_ms: int, pos_ned) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 0x0DF8: a NED position (m) for the
        autopilot's own position control (velocity, acceleration and yaw ignored). Never non-finite."""
        if not all(math.isfinite(float(p)) for p in pos_ned[:3]):
            self.counters["setpoints_refused_nonfinite"] += 1
            return
        v = self.vehicle
        self.mav.send(mavlink.MAVLink_set_position_target_local_ned_message(
            int(time_boot_ms) & 0xFFFFFFFF, v.system, v.component, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION,
            float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def send_timesync_reply(self, ts1: int) -> None:
        """The standard TIMESYNC reply to a request (tc1 = 0): tc1 = our monotonic clock in ns (never 0),
        ts1 echoed."""
        self.mav.send(mavlink.MAVLink_timesync_message(max(1, time.monotonic_ns()), int(ts1)))
        self.counters["timesync_replies"] += 1

    def _send_command(self, msg) -> None:
        if not self.defer_commands:
            self.mav.send(msg)
            return
        self._deferred.append(msg)
        if self._deferred_timer is None:
            self._deferred_timer = asyncio.get_running_loop().call_later(self.defer_max_s, self.flush_deferred)

    def has_deferred(self) -> bool:
        return bool(self._deferred)

    def flush_deferred(self) -> None:
        """Send the commands held for the next control boundary (see ``defer_commands``)."""
        if self._deferred_timer is not None:
            self._deferred_timer.cancel()
            self._deferred_timer = None
        msgs, self._deferred = self._deferred, []
        for m in msgs:
            self.mav.send(m)

    async def command(self, command: int, *params: float, retries: int = 4, timeout_s: float = 1.0,
                      allow_denied: bool = False, retry_rejected: bool = True) -> int:
        """COMMAND_LONG with ACK handling: re-sent (confirmation + 1) when unanswered or temporarily
        rejected; returns the MAV_RESULT. Raises CommandRejected on denial/failure, LinkError on silence."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        v = self.vehicle
        result = None
        for attempt in range(retries + 1):
            fut = asyncio.get_running_loop().create_future()
            self._acks[command] = fut
            self._send_command(self.mav.command_long_encode(v.system, v.component, command, attempt, *p))
            try:
                async with asyncio.timeout(timeout_s):
                    result = await fut
            except TimeoutError:
                continue
            finally:
                if self._acks.get(command) is fut:
                    del self._acks[command]
            if result == mavlink.MAV_RESULT_ACCEPTED:
                return result
            if result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and retry_rejected:
                await asyncio.sleep(0.2)
                continue
            if allow_denied:
                return result
            raise CommandRejected(command, result)
        if result is not None:
            raise CommandRejected(command, result)
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] else str(command)
        raise LinkError(f"{name}: no COMMAND_ACK from the vehicle after {retries + 1} tries")

    async def command_once(self, command: int, *params: float, retries: int = 4, timeout_s: float = 1.0) -> int:
        """COMMAND_LONG re-sent only while unanswered; returns the vehicle's MAV_RESULT, whatever it is (the
        caller decides whether and when to try again). Raises LinkError when it never answers."""
        return await self.command(command, *params, retries=retries, timeout_s=timeout_s, allow_denied=True,
                                  retry_rejected=False)

    def mode_command(self, name: str) -> tuple:
        """(MAV_CMD_DO_SET_MODE, params) for a mode name of this vehicle's autopilot (ValueError if unknown)."""
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.vehicle.autopilot == "ardupilot":
            if name not in ARDUCOPTER_MODES:
                raise ValueError(f"unknown ArduCopter mode {name!r}")
            return mavlink.MAV_CMD_DO_SET_MODE, (flag, ARDUCOPTER_MODES[name])
        main_sub = px4_mode(name)
        if main_sub is None:
            raise ValueError(f"unknown PX4 mode {name!r}")
        return mavlink.MAV_CMD_DO_SET_MODE, (flag, *main_sub)

    def in_mode(self, name: str) -> bool:
        """The last heartbeat shows mode ``name`` (PX4 names as in mavutil.px4_map and HOLD, ArduCopter as in
        mavutil.mode_mapping_acm)."""
        v = self.vehicle
        if v.autopilot == "ardupilot":
            return v.custom_mode == ARDUCOPTER_MODES.get(name, -2)
        main_sub = px4_mode(name)
        if main_sub is None:
            return False
        main, sub = main_sub
        return ((v.custom_mode >> 16) & 0xFF) == main and (main != mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
                                                           or ((v.custom_mode >> 24) & 0xFF) == sub)

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL; False (not an exception) when the vehicle refuses."""
        interval_us = -1 if rate_hz <= 0 else int(round(1e6 / rate_hz))
        try:
            await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us, retries=2, timeout_s=0.5)
            return True
        except LinkError:
            return False

    async def set_mode(self, name: str) -> None:
        """Switch flight mode by name: PX4 (OFFBOARD, HOLD, LAND, ...) or ArduCopter (GUIDED, BRAKE, LAND, ...)."""
        command, params = self.mode_command(name)
        await self.command(command, *params)

    async def arm(self, arm: bool = True) -> None:
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    async def takeoff(self, height_m: float, home_amsl_m: float | None = None) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``height_m`` above home. PX4 takes an AMSL altitude (param 7), so
        ``home_amsl_m`` is added when known; ArduPilot takes the height above home."""
        if self.vehicle.autopilot == "ardupilot":
            alt = height_m
        else:
            alt = (home_amsl_m + height_m) if home_amsl_m is not None else math.nan
        await self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)

    async def land(self) -> None:
        await self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    async def hold(self) -> None:
        """PX4: HOLD (AUTO_LOITER); ArduPilot: BRAKE."""
        await self.set_mode("BRAKE" if self.vehicle.autopilot == "ardupilot" else "HOLD")
