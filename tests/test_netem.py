"""The UDP fault-injection proxy, with real UDP sockets on 127.0.0.1 (seeded; generous statistical bounds)."""

from __future__ import annotations

import asyncio
import json
import struct
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from offboard.commands.netem import parse_partition, parse_probability, parse_seconds, parse_spec
from offboard.errors import ConfigError
from offboard.netem.proxy import Impairment, UdpProxy

REPO = Path(__file__).resolve().parents[1]
HDR = struct.Struct("<Id")  # sequence number, loop time at send


def run(coro, timeout_s: float = 30.0):
    async def bounded():
        async with asyncio.timeout(timeout_s):
            return await coro
    return asyncio.run(bounded())


class Endpoint(asyncio.DatagramProtocol):
    """A UDP socket on 127.0.0.1 that records what it receives; echo=True answers each datagram."""

    def __init__(self, echo: bool = False):
        self.echo = echo
        self.got: list[tuple[bytes, float, tuple]] = []
        self.transport: Any = None  # an asyncio.DatagramTransport once connected

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        self.got.append((data, asyncio.get_running_loop().time(), addr))
        if self.echo:
            self.transport.sendto(data, addr)

    @property
    def address(self):
        return self.transport.get_extra_info("sockname")[:2]

    def seqs(self) -> list[int]:
        return [HDR.unpack_from(d)[0] for d, _, _ in self.got]


async def endpoint(echo: bool = False) -> Endpoint:
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(lambda: Endpoint(echo), local_addr=("127.0.0.1", 0))
    return proto


def packet(seq: int, t: float, size: int = 32) -> bytes:
    return HDR.pack(seq, t).ljust(size, b"\x5a")


async def pump(client: Endpoint, dest, n: int, *, spacing_s: float = 0.0, size: int = 32) -> None:
    """Send n numbered datagrams; spacing 0 sends one per loop iteration (the proxy keeps up)."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    for k in range(n):
        if spacing_s:
            await asyncio.sleep(max(0.0, t0 + k * spacing_s - loop.time()))
        client.transport.sendto(packet(k, loop.time(), size), dest)
        if not spacing_s:  # two loop turns: the sink can read duplicates as fast as they come
            await asyncio.sleep(0)
            await asyncio.sleep(0)


async def settle(*eps: Endpoint, quiet_s: float = 0.15, max_s: float = 5.0) -> None:
    """Wait until nothing new arrived for quiet_s."""
    deadline = time.monotonic() + max_s
    last = -1
    while time.monotonic() < deadline:
        now = sum(len(e.got) for e in eps)
        if now == last:
            return
        last = now
        await asyncio.sleep(quiet_s)


def balanced(c) -> bool:
    return (c.received + c.duplicated == c.dropped_loss + c.dropped_partition + c.dropped_overflow
            + c.sent + c.send_errors + c.cancelled)


async def one_way(imp: Impairment, n: int, *, seed: int = 1, spacing_s: float = 0.0, size: int = 32):
    sink, client = await endpoint(), await endpoint()
    proxy = UdpProxy(("127.0.0.1", 0), sink.address, forward=imp, seed=seed)
    async with proxy:
        await pump(client, proxy.listen_address, n, spacing_s=spacing_s, size=size)
        await settle(sink)
        counters = proxy.counters["forward"]
    assert counters.received == n, "the proxy itself must see every datagram"
    assert balanced(counters), counters
    assert len(sink.got) == counters.sent, "the sink lost datagrams in the kernel: pace the test"
    return sink, counters


def test_clean_proxy_passes_everything_in_order_both_ways():
    async def main():
        target, client = await endpoint(echo=True), await endpoint()
        async with UdpProxy(("localhost", 0), target.address) as proxy:
            await pump(client, proxy.listen_address, 500)
            await settle(client, target)
            assert target.seqs() == list(range(500))
            assert client.seqs() == list(range(500))
            assert all(addr[:2] == proxy.listen_address for _, _, addr in client.got)  # replies from listen port
            for d in ("forward", "reverse"):
                c = proxy.counters[d]
                assert (c.received, c.sent, c.dropped_loss) == (500, 500, 0) and balanced(c)
    run(main())


@pytest.mark.timeout(30)
def test_loss_ten_percent_over_2000_datagrams():
    async def main():
        sink, c = await one_way(Impairment(loss=0.1), 2000)
        got = len(sink.got)
        assert 1800 - 90 <= got <= 1800 + 90, got  # ~6.7 sigma either side
        assert c.dropped_loss == 2000 - got and c.sent == got
        seqs = sink.seqs()
        assert seqs == sorted(seqs) and len(set(seqs)) == got  # loss alone neither reorders nor duplicates
    run(main())


@pytest.mark.timeout(30)
def test_same_seed_same_losses_other_seed_other_losses():
    async def lost(seed):
        sink, _ = await one_way(Impairment(loss=0.3), 400, seed=seed)
        return set(range(400)) - set(sink.seqs())

    async def main():
        a, b, other = await lost(7), await lost(7), await lost(8)
        assert a == b and 60 <= len(a) <= 180
        assert a != other
    run(main())


@pytest.mark.timeout(30)
def test_delay_20_plus_minus_10_ms():
    def delays(sink):
        return sorted(t_rx - HDR.unpack_from(d)[1] for d, t_rx, _ in sink.got)

    async def main():
        sink, _ = await one_way(Impairment(delay_s=0.02, jitter_s=0.01), 300, spacing_s=0.002)
        d = delays(sink)
        assert len(d) == 300
        mean = sum(d) / len(d)
        assert d[0] >= 0.0095, d[0]  # never earlier than delay - jitter
        assert 0.015 <= mean <= 0.06, mean  # upper bound generous: a loaded 2-core machine adds latency
        spread = d[int(0.9 * 300)] - d[int(0.1 * 300)]  # uniform on [10, 30] ms: p90 - p10 = 16 ms
        assert spread >= 0.008, spread
        fixed, _ = await one_way(Impairment(delay_s=0.02), 100, spacing_s=0.002)
        assert delays(fixed)[0] >= 0.0195  # no jitter: never earlier than the delay
    run(main())


@pytest.mark.timeout(30)
def test_duplication():
    async def main():
        sink, c = await one_way(Impairment(duplicate=0.25), 1000)
        seqs = sink.seqs()
        assert 1150 <= len(seqs) <= 1350, len(seqs)
        assert set(seqs) == set(range(1000))
        assert max(seqs.count(s) for s in set(seqs)) == 2
        assert c.duplicated == len(seqs) - 1000
    run(main())


@pytest.mark.timeout(30)
def test_reordering_and_none_without_it():
    def late(seqs):  # datagrams that arrive after a higher sequence number already did
        top, n = -1, 0
        for s in seqs:
            if s < top:
                n += 1
            top = max(top, s)
        return n

    async def main():
        sink, c = await one_way(Impairment(reorder=0.2, reorder_delay_s=0.02), 500, spacing_s=0.001)
        assert sorted(sink.seqs()) == list(range(500))
        assert 60 <= late(sink.seqs()) <= 140, late(sink.seqs())
        assert 60 <= c.reordered <= 140
        control, _ = await one_way(Impairment(), 500, spacing_s=0.001)
        assert late(control.seqs()) == 0
    run(main())


@pytest.mark.timeout(30)
def test_corruption_flips_exactly_the_configured_bits_at_the_configured_rate():
    async def zeros_through(imp: Impairment, n: int) -> tuple[list[int], object]:
        # all-zero datagrams: the number of set bits on arrival is the number of bits flipped
        sink, client = await endpoint(), await endpoint()
        async with UdpProxy(("127.0.0.1", 0), sink.address, forward=imp, seed=3) as proxy:
            for _ in range(n):
                client.transport.sendto(bytes(40), proxy.listen_address)
                await asyncio.sleep(0)
            await settle(sink)
        assert len(sink.got) == n and all(len(d) == 40 for d, _, _ in sink.got)
        return [sum(bin(b).count("1") for b in d) for d, _, _ in sink.got], proxy.counters["forward"]

    async def main():
        for bits in (1, 3):
            flips, c = await zeros_through(Impairment(corrupt=1.0, corrupt_bits=bits), 200)
            assert set(flips) == {bits} and c.corrupted == 200
        flips, c = await zeros_through(Impairment(corrupt=0.3), 1000)
        assert set(flips) == {0, 1} and sum(flips) == c.corrupted
        assert 300 - 80 <= c.corrupted <= 300 + 80, c.corrupted
        _, clean = await zeros_through(Impairment(), 100)
        assert clean.corrupted == 0
    run(main())


@pytest.mark.timeout(30)
def test_partition_windows_drop_everything_inside_only():
    windows = ((0.3, 0.6), (0.9, 1.0))

    async def main():
        sink, client = await endpoint(), await endpoint()
        async with UdpProxy(("127.0.0.1", 0), sink.address, forward=Impairment(partitions=windows)) as proxy:
            sent = []
            k = 0
            while proxy.elapsed_s() < 1.2:
                sent.append((k, proxy.elapsed_s()))
                client.transport.sendto(packet(k, 0.0), proxy.listen_address)
                k += 1
                await asyncio.sleep(0.005)
            await settle(sink)
            c = proxy.counters["forward"]
        got = set(sink.seqs())
        margin = 0.01
        for seq, t in sent:
            inside = any(a + margin <= t <= b - margin for a, b in windows)
            outside = all(t < a - margin or t > b + margin for a, b in windows)
            if inside:
                assert seq not in got, (seq, t)
            elif outside:
                assert seq in got, (seq, t)
        assert c.dropped_partition >= 0.3 * (0.4 / 1.2) * len(sent)
        assert balanced(c)
    run(main())


def test_periodic_partition_schedule():
    imp = Impairment(partitions=((1.0, 1.5),), partition_every_s=4.0)
    assert [imp.in_partition(t) for t in (0.5, 1.0, 1.4, 1.5, 5.2, 9.49, 9.6)] == \
        [False, True, True, False, True, True, False]


@pytest.mark.timeout(30)
def test_reverse_only_impairment_and_two_clients_get_their_own_replies():
    async def main():
        target = await endpoint(echo=True)
        a, b = await endpoint(), await endpoint()
        async with UdpProxy(("127.0.0.1", 0), target.address, reverse=Impairment(loss=0.5), seed=5) as proxy:
            for k in range(400):
                (a if k % 2 == 0 else b).transport.sendto(packet(k, 0.0), proxy.listen_address)
                await asyncio.sleep(0)
            await settle(a, b, target)
            fwd, rev = proxy.counters["forward"], proxy.counters["reverse"]
        assert len(target.got) == 400 and fwd.dropped_loss == 0  # forward untouched
        assert len({addr for _, _, addr in target.got}) == 2  # one upstream socket per client
        assert all(s % 2 == 0 for s in a.seqs()) and all(s % 2 == 1 for s in b.seqs())
        replies = len(a.got) + len(b.got)
        assert 200 - 60 <= replies <= 200 + 60 and rev.dropped_loss == 400 - replies
    run(main())


def test_loopback_only_unless_allowed():
    with pytest.raises(ConfigError, match="loopback"):
        UdpProxy(("127.0.0.1", 0), ("10.0.0.1", 9))
    with pytest.raises(ConfigError, match="loopback"):
        UdpProxy(("0.0.0.0", 0), ("127.0.0.1", 9))
    with pytest.raises(ConfigError, match="resolve"):
        UdpProxy(("127.0.0.1", 0), ("no-such-host.invalid", 9))
    UdpProxy(("127.0.0.1", 0), ("10.0.0.1", 9), allow_remote=True)  # constructed only; nothing is sent
    UdpProxy(("localhost", 0), ("127.0.0.2", 9))


def test_bad_impairments_and_cli_parsers():
    for kw in ({"loss": 1.5}, {"delay_s": -1}, {"jitter_s": float("nan")}, {"corrupt_bits": 0},
               {"partitions": ((2.0, 1.0),)}, {"partition_every_s": 2.0},
               {"partitions": ((0.0, 3.0),), "partition_every_s": 2.0}):
        with pytest.raises(ConfigError):
            Impairment(**kw)
    assert parse_probability("10%") == pytest.approx(0.1) and parse_probability("0.25") == 0.25
    assert parse_seconds("20ms") == pytest.approx(0.02) and parse_seconds("1.5s") == 1.5
    assert parse_seconds("500us") == pytest.approx(5e-4) and parse_seconds("2") == 2.0
    assert parse_partition("30:2") == (30.0, 32.0) and parse_partition("1s:500ms") == (1.0, 1.5)
    for bad in (lambda: parse_probability("x"), lambda: parse_probability("120%"), lambda: parse_seconds("-1"),
                lambda: parse_partition("3"), lambda: parse_partition("3:0"),
                lambda: parse_spec("loss", {}, "--forward"), lambda: parse_spec("wat=1", {}, "--forward")):
        with pytest.raises(ConfigError):
            bad()
    spec = parse_spec("loss=5%,delay=5ms,partition=1:0.5,partition=3:1", {"jitter_s": 0.01}, "--forward")
    assert spec == {"jitter_s": 0.01, "loss": 0.05, "delay_s": 0.005, "partitions": ((1.0, 1.5), (3.0, 4.0))}
    assert parse_spec("clean", {"loss": 0.5}, "--reverse") == {}


@pytest.mark.timeout(30)
def test_stop_cancels_delayed_datagrams_and_counts_them():
    async def main():
        sink, client = await endpoint(), await endpoint()
        proxy = UdpProxy(("127.0.0.1", 0), sink.address, forward=Impairment(delay_s=5.0))
        await proxy.start()
        await pump(client, proxy.listen_address, 50)
        await asyncio.sleep(0.05)
        await proxy.stop()
        c = proxy.counters["forward"]
        assert (c.received, c.sent, c.cancelled) == (50, 0, 50) and not sink.got
    run(main())


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_cli_runs_bounded_and_prints_counters():
    from conftest import free_port

    async def main():
        target = await endpoint(echo=True)
        listen = free_port()
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "offboard", "netem", "--listen", f"127.0.0.1:{listen}",
            "--target", f"{target.address[0]}:{target.address[1]}", "--loss", "30%",
            "--reverse", "clean", "--seed", "4", "--duration", "1.5", "--json",
            cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        line = (await proc.stdout.readline()).decode()
        assert line.startswith("netem ready: listening on 127.0.0.1:"), line
        assert "forward [loss 0.3]" in line and "reverse [clean]" in line
        client = await endpoint()
        await pump(client, ("127.0.0.1", listen), 300)
        out, err = await proc.communicate()
        assert proc.returncode == 0, err.decode()
        counters = json.loads(out.decode().strip().splitlines()[-1])
        fwd, rev = counters["forward"], counters["reverse"]
        assert fwd["received"] == 300 and 40 <= fwd["dropped_loss"] <= 140
        assert fwd["sent"] == len(target.got) and rev["dropped_loss"] == 0
        assert rev["sent"] == len(client.got) == fwd["sent"]
        assert 1.4 <= counters["elapsed_s"] <= 5.0

    run(main())


def test_cli_refuses_remote_target_with_one_line(capsys):
    """In-process through the entry point: the refusal comes before any socket is opened (the next test runs
    the real `python -m offboard netem`)."""
    from offboard.cli import main

    code = main(["netem", "--listen", "127.0.0.1:0", "--target", "192.0.2.1:14540", "--duration", "1"])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--allow-remote" in lines[0] and "Traceback" not in err


@pytest.mark.timeout(30)
def test_cli_without_duration_stops_cleanly_on_sigint():
    import signal

    async def main():
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "offboard", "netem", "--listen", "127.0.0.1:0", "--target", "127.0.0.1:9",
            "--delay", "20ms", cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        line = (await proc.stdout.readline()).decode()
        assert line.startswith("netem ready") and "duration" not in line
        proc.send_signal(signal.SIGINT)
        out, err = await asyncio.wait_for(proc.communicate(), 10)
        assert proc.returncode == 0, err.decode()
        assert "netem forward" in out.decode() and "netem reverse" in out.decode()
    run(main())


@pytest.mark.timeout(30)
def test_least_recently_heard_client_is_evicted_beyond_max_clients():
    async def main():
        target = await endpoint(echo=True)
        clients = [await endpoint() for _ in range(3)]
        async with UdpProxy(("127.0.0.1", 0), target.address, max_clients=2) as proxy:
            for k, c in enumerate(clients):
                c.transport.sendto(packet(k, 0.0), proxy.listen_address)
                await settle(c, target)
            assert [len(c.got) for c in clients] == [1, 1, 1]
            assert len(proxy._sessions) == 2 and clients[0].address not in proxy._sessions
            clients[0].transport.sendto(packet(9, 0.0), proxy.listen_address)  # comes back: new session
            await settle(clients[0], target)
            assert clients[0].seqs() == [0, 9]
            assert len({addr for _, _, addr in target.got}) == 4  # four upstream sockets in all
    run(main())
