"""A fleet on one machine: N simulated vehicles and N `offboard fly` agents in real time.

    python benchmarks/bench_fleet.py [--n 1 2 4 8 12 16 24] [--mode processes|fleet|both]

For each N, `--mode processes` starts N simulators (`python -m sim --instance i`, paced at real time, one process
each, started one after the other: each waits for the previous one's ready line) and `--mode fleet` one
`python -m sim --fleet N` (the same N vehicles, same ports and system ids, in one process); then N agents
(`python -m offboard fly --connect udpin:127.0.0.1:14540+i --target-system 1+i --json`), --stagger s apart.
Both modes start the vehicles with the same flags (--startup instant by default, so no 35 s estimator warm-up;
the GCS link on, sending to one port nobody listens on, so that no agent hears another vehicle's GCS stream).

The agents fly the paper's scenario (fly's default, `--scenario paper`), or a scenario file, or `--scenario
identified`: before the table, `offboard identify --connect` flies its excitation once on a lockstep vehicle (the
same simulator, with a truth log) and the agents fly the scenario it writes. Neither is a pure measure of the
fleet's timing: the paper's W does not cover the bundled vehicle's attitude loop (N = 1 leaves the tube on 0-1 %
of its steps); the identified scenario holds at N = 1 and 2 (100 % in the tube, no residual outside W), so beyond
that a step outside the tube is the fleet's timing.

Per N it reports:
  cpu/pair   CPU seconds of the simulator(s) and the agents, per pair, per vehicle second (psutil, summed over
             every process, over the window from --settle s after the last agent started to the first agent's
             exit; the vehicles run at real time, so a vehicle second is a wall second), and its split sim/agent
  overruns   the simulators' overruns, summed over the vehicles (from each vehicle's exit line "sim: stats
             {JSON}": times the vehicle fell more than 50 ms behind the wall clock and dropped the lag)
  solve p99  the agents' MPC step time, p99 over every step of every agent (steps.csv column solve_time_ms)
  age max    the worst age of the state the MPC step used (the flight summary's tube.age_s.max)
  rtt p99    the worst agent's TIMESYNC round trip p99 (the flight summary's link.latency_ms.p99)
  in tube    the worst agent's in-tube fraction (the flight summary's in_tube_fraction) and how many completed
  cpu wait   the share of the window a process spent runnable but waiting for a core (/proc/PID/schedstat),
             the mean over the processes: the machine's (or the fleet's own) shortage of cores
and the largest N that is clean: no overrun, every flight completed, every in-tube fraction 1.0. The machine and
its load average (before and after each N) are printed: other work on the machine counts against the fleet.

Every process started is stopped on the way out, Ctrl-C included (SIGINT, then SIGKILL after a few seconds;
each child also gets SIGTERM if this script dies, Linux PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from offboard.processes.children import exit_with_parent  # noqa: E402

STATS_PREFIX = "sim: stats "


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 0
    return f"{cpu}, {cores} core(s) usable, Python {platform.python_version()}"


def load() -> str:
    try:
        return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        return "load n/a"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def check_ports_free(instances: range) -> None:
    """Every UDP port the vehicles and agents will bind (14580+i, 18570+i, 14540+i) is free, or SystemExit(2)."""
    for i in instances:
        for port in (14580 + i, 18570 + i, 14540 + i):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    raise SystemExit(f"bench_fleet: error: udp port {port} (instance {i}) is busy; stop what "
                                     "holds it or give another --instance-base") from None


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else math.nan


class Procs:
    """The children of one N: started, sampled, stopped (always, whatever happens)."""

    def __init__(self) -> None:
        self.sims: list[subprocess.Popen] = []
        self.agents: list[subprocess.Popen] = []
        self._err: dict[int, list[str]] = {}
        self._threads: list[threading.Thread] = []

    def spawn(self, argv: list[str], stdout, kind: str) -> subprocess.Popen:
        p = subprocess.Popen(argv, cwd=REPO, stdout=stdout, stderr=subprocess.PIPE, text=True,
                             preexec_fn=exit_with_parent(os.getpid()))
        lines: list[str] = []
        self._err[p.pid] = lines
        assert p.stderr is not None
        t = threading.Thread(target=self._drain, args=(p.stderr, lines), daemon=True)
        t.start()
        self._threads.append(t)
        (self.sims if kind == "sim" else self.agents).append(p)
        return p

    @staticmethod
    def _drain(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line.rstrip("\n"))
            if len(lines) > 5000:
                del lines[:1000]

    def stderr(self, p: subprocess.Popen) -> list[str]:
        return self._err.get(p.pid, [])

    def stop(self, timeout_s: float = 8.0) -> None:
        everyone = self.agents + self.sims
        for p in everyone:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGINT)
                except OSError:
                    pass
        deadline = time.monotonic() + timeout_s
        for p in everyone:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for t in self._threads:
            t.join(timeout=2.0)


def read_ready(p: subprocess.Popen, n_lines: int, timeout_s: float) -> None:
    """Wait for n_lines lines starting "sim ready" on p's stdout (one per vehicle)."""
    assert p.stdout is not None
    seen = 0
    deadline = time.monotonic() + timeout_s
    while seen < n_lines:
        if time.monotonic() > deadline:
            raise RuntimeError(f"simulator pid {p.pid}: {seen} of {n_lines} ready lines after {timeout_s:g} s")
        line = p.stdout.readline()
        if not line:
            raise RuntimeError(f"simulator pid {p.pid} exited before it was ready (exit {p.wait()})")
        if line.startswith("sim ready"):
            seen += 1
    threading.Thread(target=lambda: p.stdout and p.stdout.read(), daemon=True).start()  # never block on stdout


def cpu_of(procs: list[psutil.Process]) -> float:
    total = 0.0
    for pp in procs:
        try:
            t = pp.cpu_times()
            total += t.user + t.system
        except psutil.Error:
            pass
    return total


def run_delay_s(procs: list[psutil.Process]) -> float:
    """Seconds the processes spent runnable but waiting for a core (Linux /proc/PID/schedstat), summed."""
    total = 0.0
    for pp in procs:
        try:
            with open(f"/proc/{pp.pid}/schedstat") as f:
                total += int(f.read().split()[1]) * 1e-9
        except (OSError, ValueError, IndexError):
            pass
    return total


def run_n(n: int, mode: str, args, workdir: Path) -> dict:
    base = args.instance_base
    instances = range(base, base + n)
    check_ports_free(instances)
    gcs_remote = free_udp_port()  # nobody listens there: the GCS streams are sent (and cost) but heard by no one
    common = ["--startup", args.startup, "--quiet", "--gcs-remote", f"127.0.0.1:{gcs_remote}"]
    procs = Procs()
    load_before = load()
    out: dict = {"n": n, "mode": mode, "load_before": load_before}
    try:
        if mode == "processes":
            for i in instances:
                p = procs.spawn([sys.executable, "-m", "sim", "--instance", str(i), *common], subprocess.PIPE, "sim")
                read_ready(p, 1, args.ready_timeout)
        else:
            p = procs.spawn([sys.executable, "-m", "sim", "--fleet", str(n), "--instance", str(base), *common],
                            subprocess.PIPE, "sim")
            read_ready(p, n, args.ready_timeout)
        summaries = []
        scenario = [] if args.scenario_path is None else ["--scenario", str(args.scenario_path)]
        for k, i in enumerate(instances):
            d = workdir / f"{mode}-n{n}-{i}"
            d.mkdir(parents=True, exist_ok=True)
            f = open(d / "fly.json", "w")
            procs.spawn([sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{14540 + i}",
                         "--target-system", str(1 + i), "--json", "--quiet", "--overwrite",
                         "--tlog", str(d / "flight.tlog"), "--steps", str(d / "steps.csv"), *scenario,
                         *args.fly_args],
                        f, "agent")
            f.close()
            summaries.append(d)
            if k < n - 1:
                time.sleep(args.stagger)
        sim_ps = [psutil.Process(p.pid) for p in procs.sims]
        agent_ps = [psutil.Process(p.pid) for p in procs.agents]
        time.sleep(args.settle)
        everyone = sim_ps + agent_ps
        w0, s0, a0, d0 = time.monotonic(), cpu_of(sim_ps), cpu_of(agent_ps), run_delay_s(everyone)
        deadline = w0 + args.flight_timeout
        w1, s1, a1, d1 = w0, s0, a0, d0
        while time.monotonic() < deadline:
            # sampled before the poll, while every process is still alive
            s_now, a_now, d_now, w_now = cpu_of(sim_ps), cpu_of(agent_ps), run_delay_s(everyone), time.monotonic()
            if any(p.poll() is not None for p in procs.agents):
                break
            w1, s1, a1, d1 = w_now, s_now, a_now, d_now
            time.sleep(0.2)
        for p in procs.agents:
            remaining = max(1.0, deadline - time.monotonic())
            try:
                p.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                p.kill()
        window = max(w1 - w0, 1e-9)
        out.update(window_s=window, cpu_sim=(s1 - s0) / window / n, cpu_agent=(a1 - a0) / window / n)
        out["sim_core_pct"] = 100 * (s1 - s0) / window
        out["cpu_wait_pct"] = 100 * (d1 - d0) / window / len(everyone)  # per process, share of the window
        for p in procs.sims:  # stop the vehicles (SIGINT: each prints its exit lines)
            p.send_signal(signal.SIGINT)
        for p in procs.sims:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        time.sleep(0.3)  # let the readers take the last lines
        stats = []
        for p in procs.sims:
            for line in procs.stderr(p):
                if line.startswith(STATS_PREFIX):
                    stats.append(json.loads(line[len(STATS_PREFIX):]))
        out["vehicles_reporting"] = len(stats)
        out["overruns"] = sum(int(s.get("overruns", 0)) for s in stats) if len(stats) == n else None
        fracs, solve, ages, rtts, completed = [], [], [], [], 0
        errors = [f"agent {i}: exit {p.returncode}: " + (procs.stderr(p) or ["(no output)"])[-1]
                  for i, p in zip(instances, procs.agents, strict=True) if p.returncode not in (0, None)]
        out["agent_errors"] = errors
        for d in summaries:
            try:
                summary = json.loads((d / "fly.json").read_text() or "null") or {}
            except ValueError:
                summary = {}
            completed += summary.get("outcome") == "completed"
            frac = summary.get("in_tube_fraction")
            fracs.append(frac if isinstance(frac, (int, float)) else 0.0)
            age = (summary.get("tube") or {}).get("age_s") or {}
            if isinstance(age.get("max"), (int, float)):
                ages.append(age["max"])
            lat = (summary.get("link") or {}).get("latency_ms") or {}
            if isinstance(lat.get("p99"), (int, float)):
                rtts.append(lat["p99"])
            try:
                with open(d / "steps.csv", newline="") as fh:
                    for row in csv.DictReader(fh):
                        try:
                            x = float(row["solve_time_ms"])
                        except (KeyError, TypeError, ValueError):
                            continue
                        if math.isfinite(x):
                            solve.append(x)
            except OSError:
                pass
        out.update(completed=completed, worst_in_tube=min(fracs) if fracs else math.nan,
                   solve_p99_ms=pct(solve, 0.99), age_max_s=max(ages) if ages else math.nan,
                   rtt_p99_ms=max(rtts) if rtts else math.nan)
    finally:
        procs.stop()
    out["load_after"] = load()
    out["clean"] = (out.get("overruns") == 0 and out.get("completed") == n and out.get("worst_in_tube") == 1.0)
    return out


def leftovers() -> list[str]:
    mine = []
    for pp in psutil.process_iter(["pid", "ppid", "cmdline"]):
        if pp.info["ppid"] == os.getpid():
            mine.append(f"{pp.info['pid']} {' '.join(pp.info['cmdline'] or [])}")
    return mine


def scenario_for(choice: str, workdir: Path) -> Path | None:
    """The scenario file the agents fly (None: the paper's, fly's default). "identified": `offboard identify
    --connect` against a lockstep vehicle of the same simulator (with its truth log), written in workdir."""
    if choice == "paper":
        print("scenario: the paper's (fly's default; its W does not cover the bundled vehicle's attitude loop)")
        return None
    if choice != "identified":
        print(f"scenario: {choice}")
        return Path(choice)
    from offboard.processes.simulator import SimProcess

    out, truth = workdir / "identified.toml", workdir / "identify-truth.csv"
    t0 = time.monotonic()
    with SimProcess(autopilot="px4", seed=1, startup="instant",
                    extra=["--truth-log", str(truth), "--lockstep-timeout", "10"]) as sim:
        r = subprocess.run([sys.executable, "-m", "offboard", "identify", "--connect", sim.url, "--out", str(out),
                            "--truth", str(truth), "--json"], cwd=REPO, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"offboard identify --connect failed (exit {r.returncode}): "
                           f"{(r.stderr.strip().splitlines() or ['no output'])[-1]}")
    res = json.loads(r.stdout)
    if not res["design"]["accepted"]:
        raise RuntimeError(f"the identified scenario's design refused: {res['design'].get('reason')}; "
                           "use --scenario paper")
    print(f"scenario: identified from this vehicle in {time.monotonic() - t0:.0f} s "
          f"(offboard identify --connect, lockstep), design accepted: {out}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1, 2, 4, 8, 12, 16, 24], help="fleet sizes to run")
    ap.add_argument("--mode", choices=("processes", "fleet", "both"), default="both",
                    help="one simulator process per vehicle, one `python -m sim --fleet N`, or both (default)")
    ap.add_argument("--instance-base", type=int, default=0, help="first instance (vehicles base..base+N-1)")
    ap.add_argument("--startup", choices=("instant", "realistic"), default="instant",
                    help="the vehicles' start-up (default instant: no estimator warm-up)")
    ap.add_argument("--stagger", type=float, default=0.5, help="wall s between agent starts (default 0.5)")
    ap.add_argument("--settle", type=float, default=3.0,
                    help="wall s after the last agent started before the CPU window opens (default 3)")
    ap.add_argument("--ready-timeout", type=float, default=120.0, help="wall s for the simulators to be ready")
    ap.add_argument("--flight-timeout", type=float, default=240.0, help="wall s for the flights")
    ap.add_argument("--workdir", default=None, help="where the agents' logs go (default a temporary folder)")
    ap.add_argument("--scenario", default="paper",
                    help="what the agents fly: paper (default), identified (identified from this vehicle in "
                         "lockstep first), or a scenario .toml")
    ap.add_argument("--fly-arg", dest="fly_args", action="append", default=[],
                    help="an extra `offboard fly` argument (repeat), e.g. --fly-arg=--hold=5")
    args = ap.parse_args(argv)
    if any(n < 1 or n > 40 for n in args.n) or not 0 <= args.instance_base <= 200 - max(args.n):
        print("bench_fleet: error: --n must be in 1..40 and --instance-base + N - 1 <= 200", file=sys.stderr)
        return 2
    modes = ["processes", "fleet"] if args.mode == "both" else [args.mode]
    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_fleet_")
        workdir = Path(tmp.name)
    else:
        workdir = Path(args.workdir)
    if args.scenario not in ("identified", "paper") and not Path(args.scenario).is_file():
        print(f"bench_fleet: error: --scenario: no file {args.scenario!r}; give identified, paper or a .toml",
              file=sys.stderr)
        return 2
    print(f"machine: {machine()}; {load()} at the start")
    print(f"vehicles: --startup {args.startup}, real time; agents {args.stagger:g} s apart, CPU window from "
          f"{args.settle:g} s after the last start to the first exit")
    try:
        args.scenario_path = scenario_for(args.scenario, workdir)
    except RuntimeError as exc:
        print(f"bench_fleet: error: {exc}", file=sys.stderr)
        return 1
    hdr = (f"{'mode':>9} {'N':>3} {'cpu/pair':>9} {'(sim':>6} {'agent)':>7} {'sim cores':>9} {'overruns':>8} "
           f"{'solve p99':>9} {'age max':>8} {'rtt p99':>8} {'in tube':>8} {'done':>5} {'cpu wait':>8} "
           f"{'load before -> after':>26}")
    results: list[dict] = []
    try:
        for mode in modes:
            print(hdr)
            for n in args.n:
                try:
                    r = run_n(n, mode, args, workdir)
                except RuntimeError as exc:
                    print(f"{mode:>9} {n:3d} failed: {exc}")
                    results.append({"n": n, "mode": mode, "clean": False})
                    continue
                results.append(r)
                ov = "?" if r["overruns"] is None else str(r["overruns"])
                print(f"{mode:>9} {n:3d} {1e3 * (r['cpu_sim'] + r['cpu_agent']):6.0f} ms {1e3 * r['cpu_sim']:5.0f} "
                      f"{1e3 * r['cpu_agent']:6.0f}) {r['sim_core_pct'] / 100:9.2f} {ov:>8} "
                      f"{r['solve_p99_ms']:6.1f} ms {r['age_max_s'] * 1e3:5.0f} ms {r['rtt_p99_ms']:5.1f} ms "
                      f"{r['worst_in_tube']:8.3f} {r['completed']:2d}/{n:<2d} {r['cpu_wait_pct']:6.1f} % "
                      f"{r['load_before'][5:]:>12} -> {r['load_after'][5:]}", flush=True)
                for e in r["agent_errors"][:3]:
                    print(f"{'':>14}{e[:200]}")
    except KeyboardInterrupt:
        print("interrupted: every process stopped")
    finally:
        left = leftovers()
        if left:
            print("bench_fleet: warning: children still running: " + "; ".join(left), file=sys.stderr)
        if tmp is not None:
            tmp.cleanup()
    print("cpu/pair: CPU s per pair per vehicle s, in ms; sim cores: the simulators' CPU in cores; solve p99: "
          "steps.csv solve_time_ms; age max: summary tube.age_s.max; rtt p99: worst summary link.latency_ms.p99; "
          "cpu wait: share of the window a process spent runnable but waiting for a core (/proc schedstat), "
          "mean over the processes: well above 0, the machine (or the fleet itself) is short of cores")
    for mode in modes:
        clean = [r["n"] for r in results if r["mode"] == mode and r.get("clean")]
        ran = [r["n"] for r in results if r["mode"] == mode]
        best = max(clean) if clean else None
        first_bad = min((r["n"] for r in results if r["mode"] == mode and not r.get("clean")), default=None)
        note = "" if first_bad is None or best is None or first_bad > best else f" (but N={first_bad} was not)"
        print(f"largest clean N ({mode}): {best if best is not None else 'none'} of {ran}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
