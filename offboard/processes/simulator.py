"""`python -m sim` as a child process on free 127.0.0.1 ports: the one way the demo, the Monte Carlo runs and
the tests start the simulator. The two meet only on the MAVLink wire (this module imports nothing of `sim`).

    sim = SimProcess(seed=3)          # lockstep, PX4 flavour, quiet; nothing started yet
    await sim.start()                 # or sim.start_sync(); or `async with` / `with`
    ... Link(sim.url) ...             # the agent's side: udpin:127.0.0.1:<agent_port> (tcp:... with transport="tcp")
    await sim.stop()                  # SIGINT, then SIGKILL after timeout_s; returns the exit code
    sim.stats()                       # the simulator's exit line "sim: stats {JSON}" as a dict, or None

Both of its output streams are read by threads while it runs (it never blocks on a full pipe): ``output`` keeps
the last lines of both, ``stderr()`` the whole standard error. The child gets SIGTERM if this process dies
(Linux PR_SET_PDEATHSIG), so no simulator outlives a killed demo or test.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from offboard.processes.children import exit_with_parent

STATS_PREFIX = "sim: stats "  # the simulator's exit line: this prefix, then one JSON object
_OUTPUT_LINES = 400           # lines of both streams kept in ``output``
_STDERR_LINES = 20000         # lines of standard error kept for ``stderr()``


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _vec(v) -> str:
    return ",".join(f"{float(x) + 0.0:.6g}" for x in v)  # + 0.0: no "-0"


def parse_stats(lines) -> dict | None:
    """The last "sim: stats {JSON}" line of ``lines`` as a dict; None when there is none or it is not a JSON
    object (an older simulator that does not print it, or a line cut short by a killed process)."""
    for line in reversed(list(lines)):
        if line.startswith(STATS_PREFIX):
            try:
                stats = json.loads(line[len(STATS_PREFIX):])
            except ValueError:
                return None
            return stats if isinstance(stats, dict) else None
    return None


class SimProcess:
    """`python -m sim` on free 127.0.0.1 ports; ``url`` is the agent's side.

    Timing: ``speedup`` S runs free at S x real time; else ``lockstep=True`` (the default) holds the vehicle at
    t = 0 until the first setpoint and steps ``period_s`` per setpoint; ``lockstep=False`` adds no timing flag
    (the simulator's default, real time). ``seed``/``start_ned`` None and ``quiet=False`` leave those flags
    out; ``gcs=False`` switches the GCS link off. ``extra`` flags come last (a later flag wins)."""

    def __init__(self, autopilot="px4", lockstep=True, speedup=None, seed=0, period_s=0.1, extra=(),
                 start_ned=(0.0, 0.0, 0.0), gcs_remote_port=None, agent_port=None, transport="udp", startup=None,
                 gcs=True, quiet=True, cwd=None):
        self.agent_port = agent_port or free_udp_port()
        self.sim_port = free_udp_port()
        self.gcs_listen = free_udp_port() if gcs else None
        self.gcs_remote = (gcs_remote_port or free_udp_port()) if gcs else None
        self.tcp_port = None
        self.url = f"udpin:127.0.0.1:{self.agent_port}"
        tcp = ["--tcp", "off"] if autopilot == "ardupilot" else []
        if transport == "tcp":
            self.tcp_port = free_tcp_port()
            tcp = ["--tcp", f"127.0.0.1:{self.tcp_port}"]
            self.url = f"tcp:127.0.0.1:{self.tcp_port}"
        gcs_args = (["--gcs-listen", f"127.0.0.1:{self.gcs_listen}", "--gcs-remote", f"127.0.0.1:{self.gcs_remote}"]
                    if gcs else ["--gcs-listen", "off"])
        self.argv = [sys.executable, "-m", "sim", "--autopilot", autopilot,
                     "--udp-listen", f"127.0.0.1:{self.sim_port}", "--udp-remote", f"127.0.0.1:{self.agent_port}",
                     *gcs_args, *tcp]
        if seed is not None:
            self.argv += ["--seed", str(seed)]
        if start_ned is not None:
            self.argv += [f"--start-ned={_vec(start_ned)}"]
        if quiet:
            self.argv += ["--quiet"]
        if speedup is not None:
            self.argv += ["--speedup", f"{speedup:g}"]
        elif lockstep:
            # wait-start: the vehicle holds at t = 0 until our first setpoint: reproducible from t = 0
            self.argv += ["--lockstep", "--lockstep-period", f"{period_s:g}", "--lockstep-wait-start"]
        if startup is not None:  # "realistic" (the simulator's default) or "instant" (ready at t = 0)
            self.argv += ["--startup", startup]
        self.argv += list(extra)
        self.cwd = cwd
        self.proc: subprocess.Popen | None = None
        self.ready_line = ""
        self.output: list[str] = []   # the last lines of stdout and stderr, in arrival order
        self._stderr: list[str] = []
        self._ready = threading.Event()
        self._readers: list[threading.Thread] = []

    # the names the simulator's own tests use: the vehicle's socket, the offboard peer's, the ready line
    listen_port = property(lambda self: self.sim_port)
    remote_port = property(lambda self: self.agent_port)
    gcs_listen_port = property(lambda self: self.gcs_listen)
    gcs_remote_port = property(lambda self: self.gcs_remote)
    ready = property(lambda self: self.ready_line)
    cmd = property(lambda self: self.argv)

    # ------------------------------------------------------------------ output
    def _read(self, stream, is_stdout: bool) -> None:
        try:
            for raw in stream:
                text = raw.rstrip("\r\n")
                self.output.append(text)
                if len(self.output) > 2 * _OUTPUT_LINES:
                    del self.output[:-_OUTPUT_LINES]
                if is_stdout:
                    if not self._ready.is_set() and text.startswith("sim ready"):
                        self.ready_line = text
                        self._ready.set()
                else:
                    self._stderr.append(text)
                    if len(self._stderr) > 2 * _STDERR_LINES:
                        del self._stderr[:-_STDERR_LINES]
        except (OSError, ValueError):
            pass
        finally:
            if is_stdout:
                self._ready.set()  # EOF before the ready line: start() sees no ready_line

    def stderr(self) -> str:
        """The simulator's standard error so far (all of it once it has exited and been stopped)."""
        return "\n".join(self._stderr) + ("\n" if self._stderr else "")

    def stats(self) -> dict | None:
        """The exit statistics ("sim: stats {JSON}": t_s, wall_s, overruns, signing, links) once it has
        stopped; None while it runs, or from a simulator that does not print them."""
        if self.proc is None or self.proc.poll() is None:
            return None
        return parse_stats(self._stderr)

    # ------------------------------------------------------------------ start
    def _spawn(self) -> None:
        # Popen in the caller's thread: PR_SET_PDEATHSIG follows the thread that forked
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, errors="replace", bufsize=1,
            env={**os.environ, "MAVLINK20": "1"}, cwd=self.cwd, start_new_session=True,
            preexec_fn=exit_with_parent(os.getpid()))
        self._readers = [threading.Thread(target=self._read, args=(s, s is self.proc.stdout), daemon=True,
                                          name=f"sim-{self.proc.pid}-{n}")
                         for n, s in (("out", self.proc.stdout), ("err", self.proc.stderr))]
        for t in self._readers:
            t.start()

    def _not_ready(self, timeout_s: float) -> RuntimeError:
        assert self.proc is not None  # called after start()
        if self.proc.poll() is None:
            return RuntimeError(f"the simulator did not say 'sim ready' within {timeout_s:g} s: "
                                + " | ".join(self.output[-5:]))
        return RuntimeError("the simulator exited before it was ready: " + " | ".join(self.output[-10:]))

    def start_sync(self, timeout_s: float = 30.0) -> SimProcess:
        """Start it and wait for its ready line (RuntimeError, the process stopped, when none comes)."""
        self._spawn()
        self._ready.wait(timeout_s)
        if not self.ready_line:
            time.sleep(0.05)  # the last lines of a simulator that exited
            err = self._not_ready(timeout_s)
            self.stop_sync()
            raise err
        return self

    async def start(self, timeout_s: float = 30.0) -> SimProcess:
        """start_sync without blocking the event loop."""
        self._spawn()
        deadline = time.monotonic() + timeout_s
        try:
            while not self._ready.is_set() and time.monotonic() < deadline:  # noqa: ASYNC110 - a reader thread sets it
                await asyncio.sleep(0.01)
        except BaseException:
            self.stop_sync(timeout_s=1.0)
            raise
        if not self.ready_line:
            await asyncio.sleep(0.05)
            err = self._not_ready(timeout_s)
            await self.stop()
            raise err
        return self

    # ------------------------------------------------------------------ stop
    def _signal(self, sig) -> None:
        assert self.proc is not None  # called after start()
        try:
            self.proc.send_signal(sig)
        except ProcessLookupError:
            pass

    def _kill(self) -> None:
        assert self.proc is not None  # called after start()
        try:
            self.proc.kill()
        except ProcessLookupError:
            pass
        self.proc.wait()

    def stop_sync(self, sig=signal.SIGINT, timeout_s: float = 5.0) -> int | None:
        """Send ``sig`` (the simulator stops cleanly on SIGINT/SIGTERM and prints its exit lines), SIGKILL
        after timeout_s; returns the exit code. Idempotent."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self._signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._kill()
        for t in self._readers:
            t.join(2.0)
        return self.proc.returncode

    async def stop(self, timeout_s: float = 5.0, sig=signal.SIGINT) -> int | None:
        """stop_sync without blocking the event loop."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self._signal(sig)
            deadline = time.monotonic() + timeout_s
            while self.proc.poll() is None and time.monotonic() < deadline:  # noqa: ASYNC110 - a process, no event
                await asyncio.sleep(0.01)
            if self.proc.poll() is None:
                self._kill()
        deadline = time.monotonic() + 2.0
        while any(t.is_alive() for t in self._readers) and time.monotonic() < deadline:  # noqa: ASYNC110
            await asyncio.sleep(0.01)
        return self.proc.returncode

    def __enter__(self) -> SimProcess:
        return self if self.proc is not None else self.start_sync()

    def __exit__(self, *exc) -> None:
        self.stop_sync()

    async def __aenter__(self) -> SimProcess:
        return self if self.proc is not None else await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()
