"""Benchmark: does an identified tube hold on a lossy, delayed link in real time?

    python benchmarks/bench_netem.py [--runs 3] [--loss 0.1] [--delay 0.02] [--jitter 0.01]
                                     [--identify-through clean|netem] [--links both|netem]
                                     [--fly-arg=--rate --fly-arg=100]

One scenario is identified from one `offboard identify --connect` flight of the bundled vehicle (PX4 flavour,
mocap-grade estimate noise), in lockstep (``--identify-through clean``, the default) or in real time through the
same impaired link (``netem``). Then every controller flies it `--runs` times in real time, each flight once on a
clean loopback link (the baseline, in the same run) and once through `offboard netem` (a separate process,
``--loss`` and ``--delay`` +- ``--jitter`` in each direction). Each flight is `offboard fly --json` in a process
of its own against a fresh `python -m sim` (speedup 1). Printed per flight: the in-tube fraction, the one-step
residuals outside W, the steps the tube was not held on, and the link's loss and latency as `fly` measured them;
then the totals per link. Nothing here is timed: the machine's load only shows in the latency.

`fly --rate` is the re-send rate of the last setpoint between control periods (default 20 Hz): a setpoint
the link lost is re-sent that much later, and until then the vehicle flies the one before.

`--identify-arg=--link-jitter --identify-arg=0.01` gives W the worst-case term for setpoints up to ±10 ms off
the time assumed (offboard/identify/link_timing.py); on the paper's geometry with the mocap estimate the design
then refuses (its budget is about 1 ms), and the line after the identification says why.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from offboard.processes.simulator import SimProcess, free_udp_port  # noqa: E402

PY = sys.executable


class Netem:
    """`offboard netem` as a process: listen where the simulator sends, forward to the agent."""

    def __init__(self, listen: int, target: int, loss: float, delay: float, jitter: float, seed: int):
        self.argv = [PY, "-m", "offboard", "netem", "--listen", f"127.0.0.1:{listen}", "--target",
                     f"127.0.0.1:{target}", "--loss", f"{loss:g}", "--delay", f"{delay:g}", "--jitter",
                     f"{jitter:g}", "--seed", str(seed), "--json"]
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> Netem:
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line.startswith("netem ready"):
            raise RuntimeError(f"netem did not start: {line!r} {self.proc.stderr.read() if self.proc.stderr else ''}")
        return self

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)


def identify(out: Path, through_netem: bool, a: argparse.Namespace) -> dict:
    truth = out.with_suffix(".truth.csv")
    argv = [PY, "-m", "offboard", "identify", "--out", str(out), "--truth", str(truth), "--json",
            *a.identify_args]
    extra = ["--estimate-noise", "mocap", "--truth-log", str(truth)]
    if not through_netem:
        with SimProcess(autopilot="px4", seed=a.seed, startup="instant", extra=[*extra, "--lockstep-timeout", "10"]) \
                as sim:
            r = subprocess.run([*argv, "--connect", sim.url], capture_output=True, text=True)
    else:
        agent, listen = free_udp_port(), free_udp_port()
        with Netem(listen, agent, a.loss, a.delay, a.jitter, a.seed), \
                SimProcess(autopilot="px4", seed=a.seed, startup="instant", lockstep=False, speedup=1.0,
                           agent_port=listen, extra=extra):
            r = subprocess.run([*argv, "--connect", f"udpin:127.0.0.1:{agent}"], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"identify failed ({r.returncode}): {r.stderr[-800:]}")
    return json.loads(r.stdout)


def fly(scenario: Path, controller: str, seed: int, netem: bool, work: Path, a: argparse.Namespace) -> dict:
    tag = f"{controller}-{seed}-{'netem' if netem else 'clean'}"
    agent = free_udp_port()
    listen = free_udp_port() if netem else agent
    argv = [PY, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{agent}", "--scenario", str(scenario),
            "--controller", controller, "--json", "--quiet", "--tlog", str(work / f"{tag}.tlog"),
            "--steps", str(work / f"{tag}.csv"), *a.fly_args]
    sim = SimProcess(autopilot="px4", seed=seed, startup="instant", lockstep=False, speedup=1.0, agent_port=listen,
                     extra=["--estimate-noise", "mocap"])
    if netem:
        with Netem(listen, agent, a.loss, a.delay, a.jitter, seed), sim:
            r = subprocess.run(argv, capture_output=True, text=True)
    else:
        with sim:
            r = subprocess.run(argv, capture_output=True, text=True)
    if not r.stdout.strip():
        return {"error": r.stderr[-400:]}
    return json.loads(r.stdout)


def row(s: dict) -> tuple:
    if "error" in s:
        return ("error", s["error"].splitlines()[-1] if s["error"] else "")
    t, ln = s["tube"], s["link"]
    lat = ln.get("latency_ms") or {}
    return (s["in_tube_fraction"], t["residual_outside_W"], t["residual_steps"], t["tube_not_held_steps"],
            ln.get("loss_fraction"), lat.get("p50"), lat.get("p99"), s["outcome_line"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="flights per controller and link (default 3)")
    ap.add_argument("--loss", type=float, default=0.10, help="drop probability each way (default 0.10)")
    ap.add_argument("--delay", type=float, default=0.020, help="one-way delay, s (default 0.020)")
    ap.add_argument("--jitter", type=float, default=0.010, help="delay +- jitter, s (default 0.010)")
    ap.add_argument("--identify-through", choices=("clean", "netem"), default="clean",
                    help="identify in lockstep (clean) or in real time through the impaired link")
    ap.add_argument("--controller", choices=("tube", "modified", "both"), default="both")
    ap.add_argument("--links", choices=("both", "netem"), default="both",
                    help="fly each seed on the clean link and through netem (both), or through netem only")
    ap.add_argument("--seed", type=int, default=1, help="the identification flight's seed; flights use 100+")
    ap.add_argument("--fly-arg", dest="fly_args", action="append", default=[], help="passed to every fly")
    ap.add_argument("--identify-arg", dest="identify_args", action="append", default=[],
                    help="passed to identify")
    ap.add_argument("--k-poles", default="0.8,0.7",
                    help="the paper's scenario with these K poles as identify's base (default 0.8,0.7: with the "
                         "paper's 0.7,0.6 the mocap estimate's share of W makes KZ overflow U)")
    ap.add_argument("--workdir", default=None)
    a = ap.parse_args()
    work = Path(a.workdir or tempfile.mkdtemp(prefix="bench-netem-"))
    work.mkdir(parents=True, exist_ok=True)
    base = work / "base.toml"
    k = [float(v) for v in a.k_poles.split(",")]
    base.write_text(resources.files("offboard").joinpath("scenarios", "paper.toml").read_text()
                    .replace("k_poles = [0.7, 0.6]", f"k_poles = [{k[0]:g}, {k[1]:g}]"))
    a.identify_args = ["--base", str(base), *a.identify_args]
    print(f"machine: {platform.node()} {platform.machine()} {os.cpu_count()} cpus, load "
          f"{os.getloadavg()[0]:.2f}; python {platform.python_version()}; logs in {work}")
    print(f"link: loss {a.loss:g} each way, delay {1e3 * a.delay:g} +- {1e3 * a.jitter:g} ms; fly args "
          f"{' '.join(a.fly_args) or '(none)'}; identify's base: the paper's scenario, K poles {a.k_poles}")
    scn = work / "identified.toml"
    t0 = time.monotonic()
    res = identify(scn, a.identify_through == "netem", a)
    d = res["design"]
    W = res["W"]["scenario"]
    print(f"identified through the {a.identify_through} link in {time.monotonic() - t0:.0f} s: model "
          f"{res['models']['x']['model']}/{res['models']['z']['model']}; W velocity half-widths "
          + ", ".join(f"{ax} {max(-W[ax]['lower'][1], W[ax]['upper'][1]):.4f}" for ax in "xyz")
          + f" m/s; design {'accepts' if d['accepted'] else 'refuses: ' + str(d.get('reason'))}")
    if not d["accepted"]:
        return
    ctrls = ("tube", "modified") if a.controller == "both" else (a.controller,)
    totals: dict = {}
    print(f"{'controller':10} {'seed':>4} {'link':6} {'in tube':>7} {'res.out W':>10} {'not held':>8} "
          f"{'loss':>6} {'p50 ms':>7} {'p99 ms':>7}  outcome")
    for c in ctrls:
        for k in range(a.runs):
            seed = 100 + k
            for netem in ((False, True) if a.links == "both" else (True,)):
                s = fly(scn, c, seed, netem, work, a)
                r = row(s)
                link = "netem" if netem else "clean"
                if r[0] == "error":
                    print(f"{c:10} {seed:>4} {link:6} error: {r[1]}")
                    continue
                tot = totals.setdefault((c, link), [0, 0, 0, 1.0])
                tot[0] += r[1]
                tot[1] += r[2]
                tot[2] += r[3]
                tot[3] = min(tot[3], r[0])

                def f(x, fmt):
                    return format(x, fmt) if x is not None else "n/a"
                print(f"{c:10} {seed:>4} {link:6} {r[0]:7.3f} {r[1]:>4}/{r[2]:<5} {r[3]:>8} "
                      f"{f(r[4], '6.3f'):>6} {f(r[5], '7.1f'):>7} {f(r[6], '7.1f'):>7}  {r[7]}", flush=True)
    print("totals (residuals outside W / residual steps, steps not held, worst in-tube fraction):")
    for (c, link), (o, n, nh, worst) in totals.items():
        print(f"  {c:9} {link:6} {o}/{n} ({100 * o / max(n, 1):.2f} %), not held {nh}, worst in tube {worst:.3f}")


if __name__ == "__main__":
    main()
