"""Delay compensation and the one-step residual of the tube controllers (a mixin of TubeController).

The full state. With the paper's double integrator the controller's state is x itself. With the first-order lag
([model] kind = "first_order_lag") each axis has a third state, the achieved acceleration a, which no vehicle
reports: the controller computes it from its own commands (the lag filter of what it sent), so its state is
(p, v, a) per axis, with (p, v) measured. Delay compensation: a command computed at the measurement time t takes
effect at t + lead, lead = [model] delay_s + age_s (step's argument: measurement age + uplink latency). The
controller predicts the state to t + lead from the measurement with the commands already sent (exact zero-order
hold segments of the model), and solves for that state. The one-step residual w (StepResult.residual) is then
the predicted state minus the model's prediction of it over one dt from the previous step's state and command
(the commands sent, exact zero-order hold): x̂_{k+1} - A x̂_k - B u_k, the quantity W bounds, so that
x̂_{k+1} - x̄_{k+1} = A_K (x̂_k - x̄_k) + w whenever u was not clipped. When the two base times were not exactly
dt apart (the age changed), the predicted state lies that much further along its path, and w counts it: it
moves x - x̄ just as a disturbance does. (A period more than 25 % off dt gives no residual: a stale period.)

Cost: one affine map per distinct pattern of zero-order-hold segments (the segment lengths and which past
command acts on each: with regular periods the same few patterns recur), built once and shared by the
controllers of a process with the same model, delays and W, so that a prediction is two small matrix-vector
products. The age is taken to the nearest AGE_RESOLUTION_S (0.5 ms): a measured age differs from step to step
by fractions of a millisecond, and each distinct age would be a new pattern (a map built, about 1 ms, in the
step); the prediction's error from the rounding is at most AGE_RESOLUTION_S / 2 times the change of command.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from typing import Any

import numpy as np

from offboard.control.design import TubeDesign
from offboard.control.model import axis_model
from offboard.control.qp.problem import Array
from offboard.control.step_result import StepResult

__all__ = ["A9", "AGE_RESOLUTION_S", "ONE", "PV9", "DelayPrediction"]

SCHEDULE_LEN = 64  # commands kept for the prediction (the newest first)
MAX_MAPS = 512  # prediction maps (and ZOH segments) cached per model (shared by the controllers of a process)
PV9 = np.array([0, 1, 3, 4, 6, 7])  # the (p, v) entries of a lag model's full state (n_full = 9)
A9 = np.array([2, 5, 8])  # its lag states a
ONE = np.ones(1)
AGE_RESOLUTION_S = 0.0005  # s: the age of a measurement is taken to the nearest multiple of this (see above)
MAX_SHARED = 32  # models whose prediction maps are shared by the controllers of a process
_ZohCache = dict[tuple[float, int], tuple[Array, Array]]
_MapCache = dict[tuple[Any, ...], tuple[Array, Array]]
_SHARED: dict[tuple[Any, ...], tuple[_ZohCache, _MapCache]] = {}


class DelayPrediction:
    """The command schedule, the lag states and the prediction maps of a controller (see the module docstring)."""

    design: TubeDesign
    n_full: int
    _lag: bool
    _zoh_cache: _ZohCache
    _maps: _MapCache

    def _setup_prediction(self, design: TubeDesign) -> None:
        """The model's lag constants and delays, W as one H-representation, and the shared prediction caches."""
        nf = design.n_full
        sc = design.scenario
        self._kind = sc.axis_model
        self._tau: Array = np.broadcast_to(np.asarray(sc.tau_s, float), (3,)).copy()  # per axis (s)
        self.delay_s: Array = np.broadcast_to(np.asarray(sc.delay_s, float), (3,)).copy()  # per axis (s)
        self._delays = sorted({float(d) for d in self.delay_s})  # the distinct delays
        self._group = [self._delays.index(float(d)) for d in self.delay_s]  # axis -> its delay's index
        self._any_delay = bool(np.any(self.delay_s > 0))
        # W on (p, v) of every block as one H-representation of the 6-vector residual (unit rows, 1e-9 tolerance)
        WA = np.zeros((0, 6))
        Wb = np.zeros(0)
        for a in design.axes:
            Wp = a.W_pv if a.W_pv is not None else a.W
            An, bn = Wp.hrep()
            rows = np.zeros((len(bn), 6))
            rows[:, list(a.state_index)] = An
            WA, Wb = np.vstack([WA, rows]), np.concatenate([Wb, bn + 1e-9])
        self._WA: Array = WA
        self._Wb: Array = Wb
        # the ZOH segments and prediction maps depend only on the model, the delays and W: shared by the
        # controllers of this process with the same ones (a new controller does not build them again)
        mk = (self._kind, tuple(self._tau.tolist()), tuple(self.delay_s.tolist()), design.n_axis, nf, WA.shape,
              WA.tobytes(), Wb.tobytes())
        shared = _SHARED.get(mk)
        if shared is None:
            shared = ({}, {})
            if len(_SHARED) < MAX_SHARED:
                _SHARED[mk] = shared
        self._zoh_cache, self._maps = shared
        self._o_w = nf + (3 if self._lag else 0)  # where w starts in the prediction's output
        self._w_out: Array | None = None

    def _clear_history(self) -> None:
        """Forget the command schedule and the lag states (a reset: the vehicle's acceleration is taken as 0)."""
        self._times: list[float] = []  # base times (measurement time + age, s) of the commands sent, in order
        self._uh: Array = np.zeros(3 * SCHEDULE_LEN)  # their commands (3 each), the newest first; axis i meets
        #                                              u delay_s[i] after its base time
        self._sorted = True  # the base times never went backwards (then the schedule is searched by bisection)
        self._a: Array = np.zeros(3)  # lag states at the last measurement time
        self._t_last: float | None = None  # last measurement time (s)
        self._k = 0  # steps since the reset (the clock when t_s is not given)
        self._prev: tuple[Array, float] | None = None  # (predicted full state, its base time) of the last step
        self._irregular = False  # this step's period was not one dt after the last step's (a stale period)
        # regular steps in a row (t - t_last = dt, the same age, a command committed at each): once they cover
        # every window the prediction looks into, the pattern of segments (the map's key) is the last step's
        self._regular = 0
        self._key: tuple[Any, ...] | None = None
        self._age = 0.0
        self._flags: tuple[bool, bool, bool] | None = None

    def _schedule(self, t_base: float, u: Array) -> None:
        if self._times and t_base < self._times[-1]:
            self._sorted = False
        self._times.append(t_base)
        if len(self._times) > SCHEDULE_LEN:
            del self._times[0]
        self._uh[3:] = self._uh[:-3]
        self._uh[:3] = u

    def _zoh(self, h: float, i: int) -> tuple[Array, Array]:
        """(A, B) of axis i's model over a segment of h seconds (cached)."""
        key = (round(h, 9), i)
        m = self._zoh_cache.get(key)
        if m is None:
            m = axis_model(h, self._kind, float(self._tau[i]))
            if len(self._zoh_cache) < MAX_MAPS:
                self._zoh_cache[key] = m
        return m

    def _at(self, t: float) -> int:
        """How many commands back (0: the newest) the command in effect at base time t is; -1: none yet."""
        times = self._times
        if self._sorted:
            j = bisect_right(times, t + 1e-9) - 1
        else:  # the schedule's order, up to the first later entry
            j = -1
            for k, te in enumerate(times):
                if te > t + 1e-9:
                    break
                j = k
        return len(times) - 1 - j if j >= 0 else -1

    def _segments(self, b0: float, b1: float) -> tuple[tuple[float, float, int], ...]:
        """The zero-order-hold segments of base times [b0, b1], cut at the commands' base times inside it:
        (rounded length, length, command index as in _at) each."""
        times = self._times
        if self._sorted:
            inside = times[bisect_right(times, b0):bisect_left(times, b1)]
        else:
            inside = [te for te in times if b0 < te < b1]
        cuts = [b0, *inside, b1]
        return tuple((round(b - a, 9), b - a, self._at(a)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)
                     if b - a > 1e-12)

    def _sig(self, b0: float, b1: float) -> tuple[tuple[float, int], ...]:
        """_segments without the exact lengths (the cache key); the common single segment without a list."""
        times = self._times
        if self._sorted:
            lo = bisect_right(times, b0)
            if lo == bisect_left(times, b1):
                h = b1 - b0
                if h <= 1e-12:
                    return ()
                # no base time in (b0, b1): the last one <= b0 + 1e-9 is the last one <= b0 when h > 1e-9
                j = lo - 1 if h > 1e-9 else bisect_right(times, b0 + 1e-9) - 1
                return ((round(h, 9), len(times) - 1 - j if j >= 0 else -1),)
            # as _segments, inline: the cuts are b0, the base times inside, b1
            n, a, sg = len(times), b0, []
            for b in [*times[lo:bisect_left(times, b1)], b1]:
                if b - a > 1e-12:
                    j = bisect_right(times, a + 1e-9) - 1
                    sg.append((round(b - a, 9), n - 1 - j if j >= 0 else -1))
                a = b
            return tuple(sg)
        return tuple((h, j) for h, _, j in self._segments(b0, b1))

    def _evolution(self, windows: Sequence[tuple[float, float] | None]) -> tuple[Array, dict[int, Array]]:
        """(Phi, {command column: its effect}) of the full state evolved on axis i over its window of base
        times (b0, b1) (None: left as it is), each segment under the command in effect at its start (exact
        zero-order hold): x(b1) = Phi x(b0) + sum of effect * uh[column]."""
        n, nf = self.design.n_axis, self.n_full
        Mx = np.eye(nf)
        gam: dict[int, Array] = {}
        for i, w in enumerate(windows):
            if w is None:
                continue
            sl = slice(n * i, n * i + n)
            Phi = np.eye(n)
            parts: list[tuple[int, Array]] = []
            for _, h, j in self._segments(*w):
                Ah, Bh = self._zoh(h, i)
                Phi = Ah @ Phi
                parts = [(c, Ah @ g) for c, g in parts]
                if j >= 0:
                    parts.append((3 * j + i, Bh[:, 0].copy()))
            Mx[sl, sl] = Phi
            for c, g in parts:
                col = gam.setdefault(c, np.zeros(nf))
                col[sl] += g
        return Mx, gam

    def _full(self, x6: Array, a: Array) -> Array:
        if not self._lag:
            return x6.copy()
        xf = np.empty(9)
        xf[PV9] = x6
        xf[A9] = a
        return xf

    def _pv(self, xf: Array) -> Array:
        return xf if not self._lag else xf[..., PV9]

    def _prepare(self, x6: Array, t_s: float | None, age_s: float) -> tuple[Array, float, Array | None]:
        """(full state when the command takes effect on each axis, its base time, last period's residual).

        Three evolutions, each exact zero-order-hold segments under the commands sent: the lag states from the
        last measurement time to this one (axis i's window [t_last - delay_i, t - delay_i] in base times); the
        state to the time the next command takes effect on axis i, t + age + delay_i; and the last step's state
        over the period, for the residual. All three are one affine map of (x, a, last state, commands),
        cached by the pattern of segments."""
        t = float(t_s) if t_s is not None else self._k * self.design.dt
        age = max(0.0, float(age_s)) if math.isfinite(age_s) else 0.0
        age = round(age / AGE_RESOLUTION_S) * AGE_RESOLUTION_S  # the same float for the same multiple
        t0 = self._t_last
        lag = self._lag and t0 is not None and t > t0 + 1e-12
        lead = age > 0 or self._any_delay
        t_base = t + age
        prev = self._prev
        res = prev is not None and abs(t_base - prev[1] - self.design.dt) <= 0.25 * self.design.dt
        self._irregular = prev is not None and not res  # a period skipped or cut short since the last step
        dt = self.design.dt
        flags = (lag, lead, res)  # which evolutions the map has: a reference change drops the residual's
        self._regular = self._regular + 1 if (t0 is not None and abs(t - t0 - dt) <= 1e-12 and age == self._age
                                              and self._sorted and flags == self._flags) else 0
        self._age, self._flags = age, flags
        if self._key is not None and self._regular >= self._regular_need:
            key = self._key
        else:
            key = self._key = self._pattern(t, t0, age, lag, lead, res, prev)
        m = self._maps.get(key)
        if m is None:
            m = self._prepare_map(key, t, age)
            if len(self._maps) < MAX_MAPS:
                self._maps[key] = m
        P, cols = m
        parts = [x6, self._a] if self._lag else [x6]
        if prev is not None and res:
            parts.append(prev[0])
        if len(cols):
            parts.append(self._uh[cols])
        parts.append(ONE)
        out = P @ np.concatenate(parts)
        nf = self.n_full
        if self._lag:
            self._a = out[nf:nf + 3]
        self._w_out = out[self._o_w:] if res else None  # (w (6), A_W w - b_W)
        self._t_last = t
        self._k += 1
        return out[:nf], t_base, out[self._o_w:self._o_w + 6] if res else None

    @property
    def _regular_need(self) -> int:
        """Regular steps after which the key repeats: the longest window (delay + age + a period) in periods,
        and two more (the command in effect at a window's start, and the residual's period)."""
        dt = self.design.dt
        return int(math.ceil((max(self._delays) + self._age + dt) / dt)) + 3

    def _pattern(self, t: float, t0: float | None, age: float, lag: bool, lead: bool, res: bool,
                 prev: tuple[Array, float] | None) -> tuple[Any, ...]:
        """The key of this step's prediction map: the patterns of zero-order-hold segments of its windows."""
        delays = self._delays
        sig = self._sig
        t_base = t + age
        lag_sig = tuple([sig(t0 - d, t - d) for d in delays]) if lag and t0 is not None else None
        lead_sig = tuple([sig(t - d, (t + age + d) - d) if t + age + d > t + 1e-12 else None for d in delays]) \
            if lead else None
        res_sig: Any = False
        if res and prev is not None:
            tp = prev[1]
            if t_base <= tp + 1e-12:
                res_sig = None
            elif (lag_sig is not None and delays[0] == 0.0 and t0 == tp and t == t_base
                  and abs(t_base - tp - self.design.dt) <= 1e-12):
                res_sig = lag_sig[0]  # the same window as the lag states' on the undelayed axes
            else:
                res_sig = sig(tp, tp + self.design.dt)
        return (lag_sig, lead_sig, res_sig)

    def _prepare_map(self, key: tuple[Any, ...], t: float, age: float) -> tuple[Array, Array]:
        """(P, cols): (x_f, [a], [w, A_W w - b_W]) = P (x6, [a], [x_prev], uh[cols], 1) for this step's
        pattern."""
        nf, lag = self.n_full, self._lag
        lagk, leadk, resk = key
        t0, prev = self._t_last, self._prev
        g = self._group
        d = [float(x) for x in self.delay_s]
        evo: list[tuple[Array, dict[int, Array]]] = []
        if lagk is not None and t0 is not None:
            evo.append(self._evolution([(t0 - d[i], t - d[i]) for i in range(3)]))
        if leadk is not None:
            evo.append(self._evolution([(t - d[i], (t + age + d[i]) - d[i]) if leadk[g[i]] is not None else None
                                        for i in range(3)]))
        if resk is not False and prev is not None:
            # the model over one dt from the last step's base time (not to this one's: see the module docstring)
            evo.append(self._evolution([(prev[1], prev[1] + self.design.dt)] * 3) if resk is not None
                       else (np.eye(nf), {}))
        cols = sorted({c for _, gm in evo for c in gm})
        na = 3 if lag else 0
        nv = 6 + na + (nf if resk is not False else 0) + len(cols) + 1  # the last: a constant 1
        cu = {c: 6 + na + (nf if resk is not False else 0) + k for k, c in enumerate(cols)}

        def apply(e: tuple[Array, dict[int, Array]], X: Array) -> Array:
            out = e[0] @ X
            for c, v in e[1].items():
                out[:, cu[c]] += v
            return out

        ev = iter(evo)
        A_in = np.zeros((3, nv))  # a at the last measurement time
        if lag:
            A_in[:, 6:9] = np.eye(3)
        if lagk is not None:
            afull = np.zeros((nf, nv))
            afull[A9] = A_in
            A_in = apply(next(ev), afull)[A9]
        X = np.zeros((nf, nv))  # full(x6, a)
        if lag:
            X[PV9, :6] = np.eye(6)
            X[A9] = A_in
        else:
            X[:, :6] = np.eye(6)
        if leadk is not None:
            X = apply(next(ev), X)
        rows = [X] + ([A_in] if lag else [])
        if resk is not False:
            Xp = np.zeros((nf, nv))
            Xp[:, 6 + na:6 + na + nf] = np.eye(nf)
            W = X - apply(next(ev), Xp)
            W = W[PV9] if lag else W
            WAb = self._WA @ W
            WAb[:, -1] -= self._Wb
            rows += [W, WAb]  # w, and A_W w - b_W (<= 0 inside W)
        return np.ascontiguousarray(np.vstack(rows)), np.array(cols, dtype=int)

    def _commit(self, res: StepResult, xf: Array, t_base: float, w: Array | None, finite: bool) -> StepResult:
        """Record the command sent (for the lag states and the prediction) and fill the residual fields."""
        if finite:
            self._schedule(t_base, res.u)
            self._prev = (xf, t_base)
        else:
            self._regular = 0  # no command recorded: the pattern changes
        if w is not None:
            res.residual = w
            res.residual_in_W = bool(self._w_out[6:].max() <= 0.0) if self._w_out is not None else None
        return res
