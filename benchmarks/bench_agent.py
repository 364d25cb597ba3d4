"""Agent benchmark: latency from a LOCAL_POSITION_NED datagram's arrival to the departure of the setpoint it
caused (p50, p99), and the whole demo in lockstep as simulated seconds per wall second.

    python benchmarks/bench_agent.py [--runs 3] [--controller tube|modified|both] [--duration 10]

Latency is measured inside the agent's process: from the transport callback that received the datagram
(perf_counter_ns) to the moment the answering setpoint is handed to sendto(), for every boundary state.
Baselines in the same process and run: the transit phase (PD law, no QP) is the agent's own overhead, and
the codec floor is pymavlink parsing one LOCAL_POSITION_NED frame plus packing one setpoint.
Aims: tube-phase p99 < 2 ms; the paper's 10 s regulation in lockstep in < 0.5 s of wall time.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def codec_floor_us(n: int = 2000) -> float:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = mavlink.MAVLink_local_position_ned_message(1000, 0.1, 0.2, -2.0, 0.0, 0.0, 0.0).pack(tx)
    rx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sp = mavlink.MAVLink_set_position_target_local_ned_message
    t = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        rx.parse_buffer(frame)
        sp(1000, 1, 1, 1, 0x0C3F, 0, 0, 0, 0, 0, 0, 0.1, 0.2, 0.3, 0, 0).pack(rx)
        t.append(time.perf_counter_ns() - t0)
    return float(np.median(t)) / 1e3


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


async def one_run(controller: str, seed: int, duration: float, design):
    from offboard.flights.demo import fly_demo

    with tempfile.TemporaryDirectory() as d:
        holder = {}

        def on_sim(sim, agent):
            holder["agent"] = agent

        s = await fly_demo(controller=controller, seed=seed, out=d, design=design, plots=False,
                           duration_s=duration, on_sim=on_sim)
        rep = holder["agent"].report
    lat: dict[str, list[float]] = {}
    for phase, ns in rep.latency_ns:
        lat.setdefault(phase, []).append(ns / 1e6)
    return s, rep, lat


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--controller", choices=("tube", "modified", "both"), default="both")
    ap.add_argument("--duration", type=float, default=10.0, help="tube phase, vehicle seconds (paper: 10)")
    args = ap.parse_args()
    from offboard import TubeDesign

    t0 = time.perf_counter()
    design = TubeDesign.from_scenario(None)
    print(f"design built in {time.perf_counter() - t0:.2f} s (start-up, not counted below)")
    floor = codec_floor_us()
    print(f"codec floor (parse 1 LOCAL_POSITION_NED + pack 1 setpoint): {floor:.1f} us median")
    ctrls = ("tube", "modified") if args.controller == "both" else (args.controller,)
    for c in ctrls:
        tube, pd, pre, solve = [], [], [], []
        tube_wall, flight_rate, tube_rate, total_wall = [], [], [], []
        for seed in range(args.runs):
            s, rep, lat = asyncio.run(one_run(c, seed, args.duration, design))
            assert s["outcome"] == "completed", s["message"]
            tube += lat.get("tube", []) + lat.get("tube_done", [])
            pd += lat.get("transit", []) + lat.get("offboard", [])
            pre += lat.get("stream", []) + lat.get("arm", []) + lat.get("takeoff", []) + lat.get("land", [])
            solve += [x * 1e3 for x in rep.solve_times_s]
            tube_wall.append(rep.tube_wall_s)
            tube_rate.append(s["duration_s"] / rep.tube_wall_s)
            (b0, w0), (b1, w1) = rep.first_answer, rep.last_state
            flight_rate.append((b1 - b0) / 1000.0 / (w1 - w0))  # from the first answered state to the end
            total_wall.append(s["wall_s"])
        print(f"\n== {c} controller, {args.runs} lockstep runs (seeds 0..{args.runs - 1}), "
              f"{args.duration:g} s tube phase each")
        print("latency datagram-in -> setpoint-out [ms]   p50      p99      n")
        for name, a in (("tube phase (MPC step)", tube), ("transit (PD, no QP)", pd), ("pre/post (zero accel)", pre)):
            print(f"  {name:<24}              {pct(a, 50):7.3f}  {pct(a, 99):7.3f}  {len(a):5d}")
        print(f"  QP solve time alone [ms]            p50 {pct(solve, 50):.3f}  p99 {pct(solve, 99):.3f}")
        print(f"  ratio tube/transit p50 {pct(tube, 50) / pct(pd, 50):.2f}, p99 {pct(tube, 99) / pct(pd, 99):.2f}; "
              f"transit p50 / codec floor {pct(pd, 50) * 1e3 / floor:.1f}")
        print(f"lockstep speed: tube phase {args.duration:g} s of vehicle time in {np.median(tube_wall):.3f} s wall "
              f"(median; max {max(tube_wall):.3f}) = {np.median(tube_rate):.1f} sim-s/wall-s; whole flight "
              f"(first answered state .. landed) {np.median(flight_rate):.1f} sim-s/wall-s; demo incl. start-up "
              f"{np.median(total_wall):.2f} s wall")
        print(f"aims: tube p99 < 2 ms: {'met' if pct(tube, 99) < 2 else 'NOT met'}; "
              "10 s regulation < 0.5 s wall: "
              f"{'met' if np.median(tube_wall) * 10 / args.duration < 0.5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
