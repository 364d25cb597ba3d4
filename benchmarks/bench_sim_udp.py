"""The whole simulated vehicle over UDP in lockstep, answered by a trivial pymavlink client.

Measures simulated seconds per wall second of the closed loop `python -m sim --lockstep` <-> client (the
client answers every boundary LOCAL_POSITION_NED with an acceleration setpoint stamped with its time_boot_ms),
for a few lockstep periods and with the default PX4 streams or only LOCAL_POSITION_NED. Baseline in the same
run: the same vehicle process free-running (no client, no pacing), so the ratio shows what the UDP round
trips cost. Reports the median over repeats and the median/p99 wall time of one boundary round trip, and (from the
sim's `sim: stats {JSON}` exit line) simulated seconds per CPU second of the vehicle process, which is less
sensitive to a loaded machine than the wall-clock figure.

    python benchmarks/bench_sim_udp.py [--sim-seconds 30] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def sim_stats(stderr: str) -> dict:
    """The simulator's exit statistics: the JSON after "sim: stats " on its last such stderr line (keys t_s,
    wall_s, cpu_s, overruns, signing, links and the counters, e.g. lockstep_misses)."""
    prefix = "sim: stats "
    lines = [line for line in stderr.splitlines() if line.startswith(prefix)]
    assert lines, f"no '{prefix}' line on the simulator's stderr:\n{stderr}"
    return json.loads(lines[-1][len(prefix):])


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def lockstep_run(sim_seconds: float, period_s: float, lpn_only: bool) -> dict:
    listen, remote = free_port(), free_port()
    cmd = [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{listen}", "--udp-remote", f"127.0.0.1:{remote}",
           "--gcs-listen", "off", "--lockstep", "--lockstep-period", str(period_s), "--start-ned", "0,0,-2",
           "--duration", str(sim_seconds), "--random-accel", "0.1", "--quiet"]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", remote))
    sock.settimeout(5.0)
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None  # PIPE
    proc.stdout.readline()
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    period_ms = int(round(period_s * 1000))
    target = ("127.0.0.1", listen)
    if lpn_only:
        for msg_id in (31, 30, 331, 33, 242, 147, 1, 245, 74, 2):  # everything but LOCAL_POSITION_NED and HEARTBEAT
            sock.sendto(mav.command_long_encode(1, 1, 511, 0, msg_id, -1, 0, 0, 0, 0, 0).pack(mav), target)
    first = None
    last_ms = -1
    round_trips = []
    t_prev = None
    answered = 0
    try:
        while True:
            try:
                data = sock.recv(65535)
            except TimeoutError:
                break
            if len(data) < 10 or data[0] != 0xFD or (data[7] | data[8] << 8 | data[9] << 16) != 32:
                continue  # only LOCAL_POSITION_NED (msgid 32) is decoded
            for m in mav.parse_buffer(data) or []:
                if m.get_type() != "LOCAL_POSITION_NED" or m.time_boot_ms % period_ms or m.time_boot_ms <= last_ms:
                    continue
                now = time.perf_counter()
                last_ms = m.time_boot_ms
                a = 0.3 * math.sin(m.time_boot_ms * 1e-3)
                sp = mav.set_position_target_local_ned_encode(m.time_boot_ms, 1, 1, 1, 0x0C3F, 0, 0, 0, 0, 0, 0,
                                                              a, -a, 0.0, 0, 0)
                sock.sendto(sp.pack(mav), target)
                answered += 1
                if first is None:
                    first = (now, m.time_boot_ms)
                    sock.sendto(mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(mav), target)
                elif t_prev is not None:
                    round_trips.append(now - t_prev)
                t_prev = now
            if proc.poll() is not None:
                break
    finally:
        proc.wait(timeout=30)
        err = proc.stderr.read()
        sock.close()
    end_wall = t_prev
    assert first is not None and end_wall is not None, "no LOCAL_POSITION_NED from the simulator"
    sim_s = (last_ms - first[1]) / 1000.0
    wall = end_wall - first[0]
    stats = sim_stats(err)
    misses = int(stats["lockstep_misses"])
    cpu = float(stats["cpu_s"])
    t_end = float(stats["t_s"])
    return {"sim_per_wall": sim_s / wall, "round_trips": round_trips, "answered": answered, "misses": misses,
            "sim_per_cpu": t_end / cpu}


def free_run(sim_seconds: float) -> tuple[float, float]:
    """The vehicle process alone: no client, pacing off (speedup 1e9): sim seconds per wall second."""
    listen, remote = free_port(), free_port()
    cmd = [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{listen}", "--udp-remote", f"127.0.0.1:{remote}",
           "--gcs-listen", "off", "--speedup", "1e9", "--start-ned", "0,0,-2", "--duration", str(sim_seconds),
           "--random-accel", "0.1", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None  # PIPE
    proc.stdout.readline()  # ready: the physics is warmed up
    proc.wait(timeout=600)
    err = proc.stderr.read()
    stats = sim_stats(err)
    wall = float(stats["wall_s"])
    cpu = float(stats["cpu_s"])
    return sim_seconds / wall, sim_seconds / cpu


def real_time_run(sim_seconds: float) -> dict:
    """The vehicle paced at real time (1 kHz physics, default streams, no client): does it keep up?"""
    listen, remote = free_port(), free_port()
    cmd = [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{listen}", "--udp-remote", f"127.0.0.1:{remote}",
           "--gcs-listen", "off", "--start-ned", "0,0,-2", "--duration", str(sim_seconds), "--quiet"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=sim_seconds * 3 + 60)
    stats = sim_stats(proc.stderr)
    return {"wall": float(stats["wall_s"]), "cpu": float(stats["cpu_s"]), "overruns": int(stats["overruns"])}


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-seconds", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"sim seconds per run {args.sim_seconds:g}, repeats {args.repeats}, python {sys.version.split()[0]}")
    rt = real_time_run(min(args.sim_seconds, 10.0))
    rt_s = min(args.sim_seconds, 10.0)
    print(f"real time (speedup 1, 1 kHz physics, default streams): {rt_s:g} sim s in {rt['wall']:.3f} wall s, "
          f"CPU {rt['cpu']:.3f} s ({100 * rt['cpu'] / rt['wall']:.1f} % of a core), overruns {rt['overruns']}")
    base = [free_run(args.sim_seconds) for _ in range(args.repeats)]
    base_med = statistics.median(b[0] for b in base)
    print(f"baseline free-run vehicle (Hold, default PX4 streams, no client): {base_med:8.1f} sim s / wall s, "
          f"{statistics.median(b[1] for b in base):8.1f} sim s / sim-process CPU s (medians)")
    print(f"{'lockstep period':>16} {'streams':>10} {'sim s/wall s':>13} {'vs free-run':>11} "
          f"{'round trip med':>15} {'p99':>9} {'misses':>7} {'sim s/CPU s':>12}")
    for period in (0.1, 0.02):
        for lpn_only in (False, True):
            runs = [lockstep_run(args.sim_seconds, period, lpn_only) for _ in range(args.repeats)]
            rate = statistics.median(r["sim_per_wall"] for r in runs)
            rts = [x for r in runs for x in r["round_trips"]]
            misses = sum(r["misses"] for r in runs)
            cpu_rate = statistics.median(r["sim_per_cpu"] for r in runs)
            print(f"{period:>14g} s {'LPN only' if lpn_only else 'default':>10} {rate:13.1f} {rate / base_med:10.2f}x "
                  f"{statistics.median(rts) * 1e3:12.2f} ms {pct(rts, 0.99) * 1e3:6.2f} ms {misses:7d} "
                  f"{cpu_rate:12.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
