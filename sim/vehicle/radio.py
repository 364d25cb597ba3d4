"""The vehicle's MAVLink links: the offboard and GCS UDP links, the TCP server and the clients it accepts, the
signing guard over all of them, and the reading, sending and counting of packets.

What arrives waits in each link's queue (`LinkState.pending`, sim/wire/streams.py) until the vehicle handles it
(`Vehicle.poll`): reading and handling are apart so that engaged lockstep reads only at its boundaries. Socket
trouble never ends the vehicle: it is counted as a handler error (`on_error`) and the loop goes on.
"""

from __future__ import annotations

import select
import sys
from collections.abc import Callable
from typing import Any

from sim.autopilot.modes import Flavour
from sim.clock.pacing import Clock, wall_now
from sim.vehicle.config import SimConfig, address
from sim.vehicle.report import SimStats
from sim.wire.mavlink_io import TcpServer, UdpLink
from sim.wire.signing import SigningGuard
from sim.wire.streams import LinkKind, LinkState, default_rates


class Radio:
    """Every link of one vehicle (build with its resolved SimConfig); `links` are the open ones."""

    def __init__(self, cfg: SimConfig, flavour: Flavour, realistic: bool, clock: Clock, stats: SimStats,
                 on_error: Callable[[str], None]):
        self._flavour, self._realistic, self._lockstep = flavour, realistic, bool(cfg.lockstep)
        self._clock = clock
        self._stats = stats
        self._on_error = on_error
        self._quiet = cfg.quiet
        self._peers_noted: set = set()
        self.links: list[LinkState] = []
        self.all_links: list[LinkState] = []  # every link ever opened (TCP clients leave `links`), for the stats
        system_id = cfg.system_id
        self.offboard = self.add(UdpLink("offboard", address(cfg.udp_listen), address(cfg.udp_remote), system_id),
                                 LinkKind.OFFBOARD)
        self.gcs: LinkState | None = None
        if cfg.gcs_enabled:
            gcs = UdpLink("gcs", address(cfg.gcs_listen), address(cfg.gcs_remote), system_id)
            self.gcs = self.add(gcs, LinkKind.GCS)
        self.tcp_server = TcpServer(address(cfg.tcp), system_id) if cfg.tcp_enabled else None
        self.ardupilot_text_id = 0  # ArduPilot: one STATUSTEXT id counter for all long (chunked) texts on all links
        self.signing: SigningGuard | None = None  # signs all sent; drops unsigned/forged/replayed (counted)
        if cfg.signing_key is not None:
            self.signing = SigningGuard(cfg.signing_key)
            for i, ls in enumerate(self.links):
                self.signing.attach(ls.link.mav, link_id=i)

    def add(self, link, kind: LinkKind) -> LinkState:
        """A newly opened link, with the default stream rates of its kind for this flavour."""
        rates = default_rates(self._flavour, kind, self._realistic, self._lockstep)
        ls = LinkState(link, kind, rates, self._clock.t_us)
        self.links.append(ls)
        self.all_links.append(ls)
        return ls

    def control_links(self) -> list[LinkState]:
        """The links a controller flies through: the offboard UDP link and every TCP client (not the GCS link)."""
        return [ls for ls in self.links if ls.control]

    @property
    def pending(self) -> bool:
        """Something received is waiting to be handled."""
        return any(ls.pending for ls in self.links)

    def fds(self) -> list:
        """What select() waits on: every open link and the TCP server."""
        fds: list[Any] = [ls.link for ls in self.links if not ls.link.closed]
        if self.tcp_server:
            fds.append(self.tcp_server)
        return fds

    def read(self, timeout_s: float) -> None:
        """select() up to timeout_s, then read every readable socket into its link's queue (and accept TCP
        clients)."""
        fds = self.fds()
        try:  # (timeout 0: one select() for all sockets, rather than a read that fails on each idle one)
            readable, _, _ = select.select(fds, [], [], max(timeout_s, 0.0))
        except InterruptedError:
            return
        except ValueError:
            readable = fds
        if not readable:
            return
        if self.tcp_server and self.tcp_server in readable:
            for tl in self.tcp_server.accept():
                if self.signing is not None:
                    self.signing.attach(tl.mav, link_id=len(self.links))
                self.add(tl, LinkKind.TCP)
        for ls in self.links:
            if ls.link not in readable or ls.link.closed:
                continue
            try:
                n_peers = len(getattr(ls.link, "peers", ()))
                ls.pending.extend(ls.link.receive())
            except Exception as exc:  # socket trouble must not end the vehicle
                self._on_error(f"receive on {ls.link.name}: {exc}")
                continue
            if len(getattr(ls.link, "peers", ())) > n_peers:
                self._note_new_peers(ls.link)

    def drop_closed_clients(self) -> None:
        """TCP clients that hung up leave `links` once their queue is handled."""
        self.links = [ls for ls in self.links if not (ls.kind == LinkKind.TCP and ls.link.closed and not ls.pending)]

    def _note_new_peers(self, link) -> None:
        """PX4 SITL behaviour: replies go to the configured remote, not to the sender; say so once per peer."""
        for peer in sorted(link.peers - self._peers_noted):
            self._peers_noted.add(peer)
            if tuple(peer) != tuple(link.remote) and not self._quiet:
                print(f"sim: {link.name} link: traffic from {peer[0]}:{peer[1]}; replies go to the configured remote "
                      f"{link.remote[0]}:{link.remote[1]} (as PX4 SITL), not to the sender", file=sys.stderr)

    def send(self, ls: LinkState, msg) -> None:
        ls.link.send(msg)
        ls.packets_out += 1
        self._stats.messages_out += 1

    def send_all(self, make) -> None:
        """make(mav) -> the message, framed by each link's own codec."""
        for ls in self.links:
            self.send(ls, make(ls.link.mav))

    def signing_text_due(self) -> str | None:
        """Rejected (unsigned, forged, replayed) frames: the STATUSTEXT with the running count, at most one per
        wall second; None when nothing is due."""
        if self.signing is None or not self.signing.rejected:
            return None
        return self.signing.report_due(wall_now())

    def close(self) -> None:
        for ls in self.links:
            try:
                ls.link.close()
            except Exception:
                pass
        if self.tcp_server:
            self.tcp_server.close()
