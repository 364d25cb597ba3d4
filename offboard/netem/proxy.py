"""A UDP fault-injection proxy ("netem" in user space): loss, delay and jitter, duplication, reordering,
corruption and timed partitions between two UDP endpoints, seeded and bounded in time.

    client  --(forward)-->  [listen]  UdpProxy  [per-client socket]  --(forward)-->  target
    client  <--(reverse)--  [listen]  UdpProxy  [per-client socket]  <--(reverse)--  target

Each client address that sends to the listen port gets its own upstream socket, connected to the target
(like a NAT), so the target's replies go back to the client they answer, from the listen port. Each
direction has its own `Impairment` and its own random stream (seeded from ``seed`` and the direction),
so a run is reproducible for the same arrival order.

Per datagram, in order: partition (all dropped while a window is open) -> loss -> corruption (flip
``corrupt_bits`` random bits) -> duplication (one extra copy) -> for each copy a delay drawn uniformly
in [delay - jitter, delay + jitter] (clipped at 0), plus ``reorder_delay_s`` with probability
``reorder`` (later datagrams overtake it). Note that jitter alone also reorders, as with Linux netem.

Loopback only by default: the listen and target addresses must be loopback (127.0.0.0/8, IPv4) unless
``allow_remote=True`` (``--allow-remote``).

This module is the proxy loop (`UdpProxy`, `ProxyThread`); the impairment model it applies (`Impairment`,
`Counters`, the address helpers) is offboard/netem/model.py.

Use (the CLI is ``offboard netem``; see offboard/commands/netem.py)::

    proxy = UdpProxy(("127.0.0.1", 14541), ("127.0.0.1", 14540),
                     forward=Impairment(loss=0.1, delay_s=0.02, jitter_s=0.01),
                     reverse=Impairment(loss=0.1, delay_s=0.02, jitter_s=0.01), seed=1)
    await proxy.run(duration_s=60)          # or: await proxy.start(); ...; await proxy.stop()
    print(proxy.report())

From synchronous code (a test that starts the simulator and the agent as processes), `ProxyThread`
runs the proxy on its own loop in a thread: ``with ProxyThread(proxy): ...``.
"""

from __future__ import annotations

import asyncio
import collections
import ipaddress
import random
import socket

from offboard.errors import ConfigError
from offboard.netem.model import DIRECTIONS, Counters, Impairment, resolve_ipv4

__all__ = ["Impairment", "ProxyThread", "UdpProxy"]  # Impairment: the model, re-exported for the API above


class _Session:
    """One client: its address, its upstream socket (connected to the target) and a small backlog."""

    def __init__(self, client: tuple[str, int]):
        self.client = client
        self.transport: asyncio.DatagramTransport | None = None
        self.backlog: list[bytes] = []
        self.closed = False


class _ListenProtocol(asyncio.DatagramProtocol):
    def __init__(self, proxy: UdpProxy):
        self.proxy = proxy

    def datagram_received(self, data: bytes, addr) -> None:
        self.proxy._from_client(data, addr[:2])

    def error_received(self, exc: Exception) -> None:  # ICMP errors from a client: ignore
        pass


class _UpstreamProtocol(asyncio.DatagramProtocol):
    def __init__(self, proxy: UdpProxy, session: _Session):
        self.proxy, self.session = proxy, session

    def datagram_received(self, data: bytes, addr) -> None:
        self.proxy._from_target(data, self.session)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable: target not up yet
        pass


def _tune(sock: socket.socket) -> None:
    for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
        except OSError:
            pass


class UdpProxy:
    """UdpProxy(listen, target, *, forward=Impairment(), reverse=Impairment(), seed=0,
    allow_remote=False, max_clients=16, max_in_flight=100_000)

    listen, target: (host, port); listen port 0 picks a free one (see `listen_address` after `start`).
    forward: client -> target impairment; reverse: target -> client (replies).
    """

    def __init__(self, listen: tuple[str, int], target: tuple[str, int], *,
                 forward: Impairment | None = None, reverse: Impairment | None = None, seed: int = 0,
                 allow_remote: bool = False, max_clients: int = 16, max_in_flight: int = 100_000) -> None:
        self.listen = resolve_ipv4(listen[0], int(listen[1]), "--listen")
        self.target = resolve_ipv4(target[0], int(target[1]), "--target")
        if self.target[1] == 0:
            raise ConfigError("--target: port 0 is not a destination; give the port the target listens on")
        if not allow_remote:
            for what, (ip, _) in (("--listen", self.listen), ("--target", self.target)):
                if not ipaddress.ip_address(ip).is_loopback:
                    raise ConfigError(f"{what}: {ip} is not a loopback address; netem works on 127.0.0.0/8 "
                                      "only, unless you pass --allow-remote (allow_remote=True)")
        if max_clients < 1 or max_in_flight < 1:
            raise ConfigError("max_clients/max_in_flight: must be at least 1")
        self.impairments = {"forward": forward or Impairment(), "reverse": reverse or Impairment()}
        self.seed = int(seed)
        self.allow_remote = allow_remote
        self.max_clients = max_clients
        self.max_in_flight = max_in_flight
        self.counters = {d: Counters() for d in DIRECTIONS}
        self._rng = {d: random.Random(f"tubeflight-netem:{self.seed}:{d}") for d in DIRECTIONS}
        self._sessions: collections.OrderedDict[tuple[str, int], _Session] = collections.OrderedDict()
        self._pending: dict[asyncio.TimerHandle, str] = {}
        self._listen_transport: asyncio.DatagramTransport | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started_at: float | None = None
        self._stopped: asyncio.Event | None = None
        self._tasks: set[asyncio.Task] = set()

    # ---- lifecycle
    async def start(self) -> None:
        if self._listen_transport is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self.listen)
        except OSError as exc:
            sock.close()
            raise ConfigError(f"--listen: cannot bind {self.listen[0]}:{self.listen[1]} ({exc.strerror}); "
                              "pick a free port") from None
        _tune(sock)
        sock.setblocking(False)
        self._listen_transport, _ = await self._loop.create_datagram_endpoint(
            lambda: _ListenProtocol(self), sock=sock)
        self._started_at = self._loop.time()

    @property
    def _running_loop(self) -> asyncio.AbstractEventLoop:
        """The event loop the proxy runs in (set by `start`)."""
        assert self._loop is not None, "UdpProxy.start() has not run"
        return self._loop

    @property
    def _stop_event(self) -> asyncio.Event:
        """Set when the proxy stops (created by `start`)."""
        assert self._stopped is not None, "UdpProxy.start() has not run"
        return self._stopped

    @property
    def listen_address(self) -> tuple[str, int]:
        """The bound (host, port) of the listen socket (after `start`)."""
        if self._listen_transport is None:
            return self.listen
        return self._listen_transport.get_extra_info("sockname")[:2]

    @property
    def started_at(self) -> float | None:
        """The event loop time (loop.time()) at which the partition clock started."""
        return self._started_at

    def elapsed_s(self) -> float:
        return 0.0 if self._started_at is None else self._running_loop.time() - self._started_at

    async def stop(self) -> None:
        """Close the sockets; datagrams still delayed are dropped (counted as cancelled)."""
        if self._listen_transport is None:
            return
        for handle, direction in list(self._pending.items()):
            handle.cancel()
            self.counters[direction].cancelled += 1
        self._pending.clear()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for s in self._sessions.values():
            self.counters["forward"].cancelled += len(s.backlog)  # upstream socket never came up
            s.backlog.clear()
            s.closed = True
            if s.transport is not None:
                s.transport.close()
        self._sessions.clear()
        self._listen_transport.close()
        self._listen_transport = None
        self._stop_event.set()
        await asyncio.sleep(0)  # let the transports finish closing

    def request_stop(self) -> None:
        """Make `run` return soon (for signal handlers)."""
        if self._stopped is not None:
            self._stopped.set()

    async def run(self, duration_s: float | None = None) -> None:
        """Start, forward until duration_s passes (None: until `request_stop` or cancel), then stop."""
        await self.start()
        try:
            if duration_s is None:
                await self._stop_event.wait()
            else:
                try:
                    await asyncio.wait_for(self._stop_event.wait(), duration_s)
                except TimeoutError:
                    pass
        finally:
            await self.stop()

    async def __aenter__(self) -> UdpProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    # ---- the data path
    def _from_client(self, data: bytes, client: tuple[str, int]) -> None:
        session = self._sessions.get(client)
        if session is None:
            session = self._open_session(client)
        else:
            self._sessions.move_to_end(client)
        self._impair("forward", data, lambda d, s=session: self._send_upstream(s, d))

    def _from_target(self, data: bytes, session: _Session) -> None:
        if session.closed or self._listen_transport is None:
            return
        self._impair("reverse", data, lambda d, c=session.client: self._send_to_client(c, d))

    def _open_session(self, client: tuple[str, int]) -> _Session:
        while len(self._sessions) >= self.max_clients:  # evict the least recently heard client
            _, old = self._sessions.popitem(last=False)
            old.closed = True
            if old.transport is not None:
                old.transport.close()
        session = _Session(client)
        self._sessions[client] = session
        task = self._running_loop.create_task(self._connect_upstream(session))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return session

    async def _connect_upstream(self, session: _Session) -> None:
        local = "127.0.0.1" if ipaddress.ip_address(self.target[0]).is_loopback else "0.0.0.0"
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((local, 0))
            _tune(sock)
            sock.connect(self.target)
            sock.setblocking(False)
            transport, _ = await self._running_loop.create_datagram_endpoint(
                lambda: _UpstreamProtocol(self, session), sock=sock)
        except OSError:
            sock.close()
            self.counters["forward"].send_errors += len(session.backlog)
            session.backlog.clear()
            session.closed = True
            self._sessions.pop(session.client, None)
            return
        if session.closed:
            transport.close()
            return
        session.transport = transport
        backlog, session.backlog = session.backlog, []
        for d in backlog:
            self._emit_upstream(session, d)

    def _send_upstream(self, session: _Session, data: bytes) -> None:
        if session.closed:
            self.counters["forward"].send_errors += 1
        elif session.transport is None:
            if len(session.backlog) < 1024:
                session.backlog.append(data)
            else:
                self.counters["forward"].dropped_overflow += 1
        else:
            self._emit_upstream(session, data)

    def _emit_upstream(self, session: _Session, data: bytes) -> None:
        c = self.counters["forward"]
        transport = session.transport
        assert transport is not None  # only called once the upstream socket is up
        try:
            transport.sendto(data)
        except OSError:
            c.send_errors += 1
            return
        c.sent += 1
        c.bytes_sent += len(data)

    def _send_to_client(self, client: tuple[str, int], data: bytes) -> None:
        c = self.counters["reverse"]
        if self._listen_transport is None:
            c.send_errors += 1
            return
        try:
            self._listen_transport.sendto(data, client)
        except OSError:
            c.send_errors += 1
            return
        c.sent += 1
        c.bytes_sent += len(data)

    def _impair(self, direction: str, data: bytes, send) -> None:
        imp, rng, c = self.impairments[direction], self._rng[direction], self.counters[direction]
        c.received += 1
        c.bytes_received += len(data)
        if imp.partitions and imp.in_partition(self.elapsed_s()):
            c.dropped_partition += 1
            return
        if imp.loss and rng.random() < imp.loss:
            c.dropped_loss += 1
            return
        if imp.corrupt and data and rng.random() < imp.corrupt:
            buf = bytearray(data)
            nbits = len(buf) * 8
            for bit in rng.sample(range(nbits), min(imp.corrupt_bits, nbits)):
                buf[bit >> 3] ^= 1 << (bit & 7)
            data = bytes(buf)
            c.corrupted += 1
        copies = 1
        if imp.duplicate and rng.random() < imp.duplicate:
            copies = 2
            c.duplicated += 1
        for _ in range(copies):
            delay = imp.delay_s
            if imp.jitter_s:
                delay += rng.uniform(-imp.jitter_s, imp.jitter_s)
            if imp.reorder and rng.random() < imp.reorder:
                delay += imp.reorder_delay_s
                c.reordered += 1
            delay = max(0.0, delay)
            if delay <= 0.0:
                send(data)
            elif len(self._pending) >= self.max_in_flight:
                c.dropped_overflow += 1
            else:
                self._schedule(delay, direction, send, data)

    def _schedule(self, delay: float, direction: str, send, data: bytes) -> None:
        box: list[asyncio.TimerHandle] = []

        def fire() -> None:
            self._pending.pop(box[0], None)
            send(data)
        box.append(self._running_loop.call_later(delay, fire))
        self._pending[box[0]] = direction

    # ---- reporting
    def report(self) -> str:
        """Counters of both directions, one line each."""
        lines = []
        for d in DIRECTIONS:
            c = self.counters[d]
            src, dst = ("client", f"{self.target[0]}:{self.target[1]}") if d == "forward" else \
                (f"{self.target[0]}:{self.target[1]}", "client")
            lines.append(
                f"netem {d:7s} {src} -> {dst} [{self.impairments[d].describe()}]: received {c.received}, "
                f"sent {c.sent}, lost {c.dropped_loss}, partitioned {c.dropped_partition}, "
                f"duplicated {c.duplicated}, reordered {c.reordered}, corrupted {c.corrupted}, "
                f"overflow {c.dropped_overflow}, send errors {c.send_errors}, cancelled {c.cancelled}")
        return "\n".join(lines)


class ProxyThread:
    """Run a UdpProxy on its own event loop in a daemon thread, for synchronous tests and scripts:

        with ProxyThread(UdpProxy(("127.0.0.1", 0), ("127.0.0.1", 14540), forward=...)) as proxy:
            port = proxy.listen_address[1]     # bound before __enter__ returns
            ...                                # run the sim / agent against it
        print(proxy.report())                  # counters are final after the with block
    """

    def __init__(self, proxy: UdpProxy, duration_s: float | None = None):
        import threading

        self.proxy = proxy
        self.duration_s = duration_s
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=self._main, name="netem", daemon=True)

    def _main(self) -> None:
        async def serve():
            self._loop = asyncio.get_running_loop()
            try:
                await self.proxy.start()
            finally:
                self._ready.set()
            await self.proxy.run(self.duration_s)

        try:
            asyncio.run(serve())
        except BaseException as exc:  # noqa: BLE001 - re-raised in __enter__/__exit__
            self._error = exc
            self._ready.set()

    def __enter__(self) -> UdpProxy:
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error
        return self.proxy

    def __exit__(self, *exc) -> None:
        if self._loop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self.proxy.request_stop)
        self._thread.join(10)
        if self._error is not None and exc[0] is None:
            raise self._error
