"""The link's statistics: frame loss, one-way latency and the vehicle's clock, from what the link receives.

``link.stats`` is a LinkStats; ``link.stats.as_dict()`` gives it as numbers for the report:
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

import collections
import math
import time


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
