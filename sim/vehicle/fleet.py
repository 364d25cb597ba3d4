"""`python -m sim --fleet N`: N vehicles served by one process, paced at real time (or --speedup S).

Vehicle k (k = 0..N-1) is exactly the vehicle `python -m sim --instance I+k` would be (I = --instance, default 0):
its own ports (offboard 14580+I+k / 14540+I+k, GCS 18570+I+k, TCP 5760+10*(I+k)), its own system id 1+I+k, its
own streams, autopilot, physics and statistics; every other flag applies to all N. One loop serves them all: it
waits (one select() on every vehicle's sockets) until the first vehicle's next event is due on the wall clock or
a packet arrives, then runs each vehicle whose event is due, each as its own process would (sim/vehicle/vehicle.py
`Vehicle.event`, `advance`; sim/vehicle/paced_wait.py `overrun`; a quiet event, the bare autopilot tick, waits for
the next one or the next packet as in `PacedWait.until`). Since the clocks start together, the vehicles' events
fall due together and one wake-up serves all of them, instead of one per process.

Prints each vehicle's ready line (one per vehicle, in instance order), then "sim fleet ready: N vehicles,
instances I..I+N-1"; at the exit each vehicle's exit lines ("sim: stopped ...", "sim: stats {JSON}" with its
"instance" and "system_id"; cpu_s is the whole process's), then "sim: fleet stats {JSON}" (vehicles, wall_s,
cpu_s). Not with --lockstep (a held clock would hold every vehicle) nor with explicit ports (--udp-listen,
--udp-remote, --gcs-listen, --tcp: they are per instance); --gcs-remote (shared) is allowed.
"""

from __future__ import annotations

import dataclasses
import json
import select
import sys
import time

from sim.clock.pacing import MAX_LAG_S, wall_now
from sim.vehicle.config import SimConfig
from sim.vehicle.process import freeze_heap
from sim.vehicle.vehicle import Vehicle

MAX_FLEET = 100


def fleet_configs(cfg: SimConfig, n: int) -> list[SimConfig]:
    """The N vehicles' configs: `cfg` with instance I, I+1, ..., I+N-1 (ValueError with the option to fix)."""
    if not 1 <= n <= MAX_FLEET:
        raise ValueError(f"--fleet: {n} vehicles; give 1..{MAX_FLEET}")
    if cfg.instance + n - 1 > 200:
        raise ValueError(f"--fleet {n} --instance {cfg.instance}: the last instance would be "
                         f"{cfg.instance + n - 1}; instances go up to 200")
    if n > 1 and cfg.lockstep:
        raise ValueError("--fleet: not with --lockstep (a held clock would hold every vehicle); run one "
                         "`python -m sim --lockstep --instance I` per vehicle")
    if n > 1:
        for flag, value in (("--udp-listen", cfg.udp_listen), ("--udp-remote", cfg.udp_remote),
                            ("--gcs-listen", cfg.gcs_listen), ("--tcp", cfg.tcp)):
            if value is not None:
                raise ValueError(f"--fleet: not with {flag} (every vehicle has its own ports, from its instance); "
                                 "give --instance I for the first vehicle instead")
    return [dataclasses.replace(cfg, instance=cfg.instance + k) for k in range(n)]


class Fleet:
    """N Vehicles in one loop (build with their configs, then `run()`)."""

    def __init__(self, cfgs: list[SimConfig], out=None):
        self.out = out if out is not None else sys.stdout
        self.vehicles: list[Vehicle] = []
        try:
            for c in cfgs:
                self.vehicles.append(Vehicle(c, out=self.out))
        except BaseException:
            self.close()
            raise
        self._stop = False

    def request_stop(self, *_args) -> None:
        self._stop = True
        for v in self.vehicles:
            v.request_stop()

    def close(self) -> None:
        for v in self.vehicles:
            v.close()

    def ready_line(self) -> str:
        first, last = self.vehicles[0].cfg.instance, self.vehicles[-1].cfg.instance
        return f"sim fleet ready: {len(self.vehicles)} vehicles, instances {first}..{last}"

    def _owners(self) -> dict[int, Vehicle]:
        """fileno -> the vehicle whose socket it is (TCP clients come and go: rebuilt at every wait)."""
        return {f.fileno(): v for v in self.vehicles for f in v.radio.fds()}

    def run(self) -> int:
        """Print the ready lines and fly every vehicle until stopped (SIGINT/SIGTERM) or --duration."""
        freeze_heap()  # before the ready lines, as a single vehicle does
        for v in self.vehicles:
            print(v.ready_line(), file=self.out, flush=True)
        print(self.ready_line(), file=self.out, flush=True)
        for v in self.vehicles:
            if v.paced.waits_for_tcp():  # ArduPilot: every vehicle holds t = 0 until its first TCP client
                v.paced.wait_for_tcp_client()
        now = wall_now()
        for v in self.vehicles:  # one time base: the vehicles' events fall due together
            v.clock.rebase(now)
        wall0, cpu0 = wall_now(), time.process_time()
        ends = [v.end_us() for v in self.vehicles]
        t_next = [v.event() for v in self.vehicles]
        active = [k for k in range(len(self.vehicles)) if not self._ended(k, ends[k])]
        try:
            while active and not self._stop:
                self._wait(active, t_next)
                if self._stop:
                    break
                now = wall_now()  # vehicles that overrun in one pass restart on one time base (events together)
                for k in active:
                    v = self.vehicles[k]
                    t_next[k] = self._quiet_event(v, t_next[k], force=False)
                    delay = v.clock.wall_delay_until(t_next[k])
                    if delay > 0:
                        continue
                    if delay < -MAX_LAG_S:  # starved of CPU: slow down rather than race to catch up
                        v.paced.overrun()
                        v.clock.rebase(now)
                    v.advance(t_next[k])
                    end = ends[k]
                    if end is not None and v.clock.t_us >= end:
                        continue
                    t_next[k] = v.event()
                active = [k for k in active if not self._ended(k, ends[k])]
        finally:
            wall, cpu = wall_now() - wall0, time.process_time() - cpu0
            for v in self.vehicles:
                v.report(wall, cpu)
            record = {"vehicles": len(self.vehicles), "wall_s": wall, "cpu_s": cpu,
                      "overruns": sum(v.stats.overruns for v in self.vehicles)}
            print("sim: fleet stats " + json.dumps(record, separators=(",", ":")), file=sys.stderr, flush=True)
            self.close()
        return 0

    def _ended(self, k: int, end_us: int | None) -> bool:
        return end_us is not None and self.vehicles[k].clock.t_us >= end_us

    def _wait(self, active: list[int], t_next: list[int]) -> None:
        """Until the first active vehicle's next event is due on the wall clock: select() on every socket and
        let each vehicle handle what it received (a handler may bring its next event forward)."""
        while not self._stop:
            delay = min(self._wake_delay(self.vehicles[k], t_next[k]) for k in active)
            if delay <= 0:
                return
            owners = self._owners()
            try:
                readable, _, _ = select.select(list(owners), [], [], min(delay, 0.05))
            except InterruptedError:
                continue
            seen: set[int] = set()
            for fd in readable:
                v = owners[fd]
                if id(v) in seen:
                    continue
                seen.add(id(v))
                k = self.vehicles.index(v)
                if k not in active:
                    v.poll(0.0)
                    continue
                v.radio.read(0.0)
                if v.radio.pending:  # a quiet event due before the packet runs first
                    t_next[k] = self._quiet_event(v, t_next[k], force=True)
                if v.poll(0.0):
                    t_next[k] = min(t_next[k], v.next_event_us())

    @staticmethod
    def _wake_delay(v: Vehicle, t_next: int) -> float:
        """Wall s until vehicle v needs the process awake: its next event, or the one after a quiet one."""
        later = v.paced.quiet_until(t_next)
        return v.clock.wall_delay_until(t_next if later is None else later)

    @staticmethod
    def _quiet_event(v: Vehicle, t_next: int, force: bool) -> int:
        """Run v's quiet event at t_next (the bare tick, sim/vehicle/paced_wait.py `PacedWait.quiet_until`) if it is
        due and something follows it (force: a packet arrived; else the event after it is due too); returns v's
        next event time."""
        later = v.paced.quiet_until(t_next)
        if later is None or v.clock.wall_delay_until(t_next) > 0:
            return t_next
        if not force and v.clock.wall_delay_until(later) > 0:
            return t_next
        v.advance(t_next)
        return v.event(read=False)
