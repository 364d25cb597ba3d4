"""Per-axis prediction models from u (commanded acceleration) to the motion, and their one-step residuals.

Per paper axis (x = N, y = E, z = up), sampled at dt on the segments flown on acceleration setpoints:
  di          the paper's double integrator: the achieved acceleration is u itself;
  di+delay    the achieved acceleration is u(t - d);
  lag         first-order lag: a' = (u - a) / tau, a(segment start) = 0 (the vehicle was holding);
  lag+delay   the lag driven by u(t - d).
The commanded input is integrated exactly as it was flown (setpoints are not aligned with the dt grid), on a
fine grid of dt / SUB. The one-step residual of interval [t_k, t_k + dt] is, in (p [m], v [m/s]),
    w_k = ( p_{k+1} - p_k - v_k dt - int (t_{k+1} - s) a(s) ds ,  v_{k+1} - v_k - int a(s) ds ),
which for the double integrator with u constant over the interval is w = x_{k+1} - A x_k - B u_k of eq. (6).
For the lag models the lag state a is the model's own (it is known from u), so W stays in (p, v).

tau and d are fitted per axis on the fit part of the data by a grid (tau log-spaced, d in steps of dt / SUB)
and a 1-D refinement of tau, minimising the RMS of the H-step velocity prediction error (H = 1 on truth;
on a noisy estimate a longer window averages the noise out). The model is then picked on the HELD-OUT part:
the one with the smallest held-out score, unless a simpler one is within PARSIMONY of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.optimize
import scipy.signal

from offboard.identify.readers import Flight

AXES = ("x", "y", "z")
SUB = 20  # fine steps per dt
TAUS = np.concatenate([[0.0], np.geomspace(0.02, 1.0, 25)])
MAX_DELAY_S = 0.3
PARSIMONY = 0.05  # a more complex model must lower the held-out score by at least 5 %
MODELS = ("di", "di+delay", "lag", "lag+delay")
COMPLEXITY = {"di": 0, "di+delay": 1, "lag": 1, "lag+delay": 2}


@dataclass
class Data:
    """The sampled segments of a set of flights for one state source, stacked (n_seg, K_max, ...) and padded."""

    dt: float
    flights: list
    sources: list  # per flight: "truth" or "estimate"
    seg_flight: np.ndarray  # (n_seg,) flight index of each segment
    K: np.ndarray  # (n_seg,) intervals per segment
    t: np.ndarray  # (n_seg, K_max + 1) grid times
    p: np.ndarray  # (n_seg, K_max + 1, 3) state at the grid (the chosen source), paper axes
    v: np.ndarray
    role: np.ndarray  # (n_seg, K_max) "fit" | "held" | "" (padding) per interval
    cache: dict = field(default_factory=dict)  # delay step -> commanded u on the fine grid (n_seg, K_max*SUB, 3)

    @property
    def valid(self) -> np.ndarray:
        return self.role != ""

    def roles(self) -> np.ndarray:
        return self.role[self.valid]


def sample(flights: list[Flight], dt: float, source: str = "auto", holdout: str = "halves") -> Data:
    """Sample every acceleration segment of every flight on a dt grid.

    source: "truth" (truth where the log has it, else the estimate: "auto"), or "estimate".
    holdout: "halves" (each segment's first half fits, its second half is held out; a doublet's two halves
    carry the same excitation) or "last-flight" (the last flight is held out; needs two or more)."""
    rows, sources = [], []
    for fi, fl in enumerate(flights):
        st = fl.truth if (source in ("auto", "truth") and fl.truth is not None) else fl.estimate
        sources.append("truth" if st is fl.truth else "estimate")
        for t0, t1 in fl.segments:
            K = int(np.floor((t1 - t0) / dt + 1e-9))
            t = t0 + dt * np.arange(K + 1)
            t = t[(t >= st.t[0]) & (t <= st.t[-1])]
            if len(t) < 5:
                continue
            p, v = st.at(t)
            if holdout == "last-flight":
                role = np.full(len(t) - 1, "held" if fi == len(flights) - 1 else "fit")
            else:
                role = np.where(t[:-1] + dt / 2 < 0.5 * (t0 + t1), "fit", "held")
            rows.append((fi, t, p, v, role))
    n = len(rows)
    Km = max((len(r[1]) - 1 for r in rows), default=0)
    T = np.zeros((n, Km + 1))
    P = np.zeros((n, Km + 1, 3))
    V = np.zeros((n, Km + 1, 3))
    R = np.full((n, Km), "", dtype="<U4")
    Kn = np.zeros(n, int)
    for i, (_fi, t, p, v, role) in enumerate(rows):
        k = len(t) - 1
        Kn[i] = k
        T[i, :k + 1], P[i, :k + 1], V[i, :k + 1], R[i, :k] = t, p, v, role
        T[i, k + 1:] = t[-1] + dt * np.arange(1, Km - k + 1)
        P[i, k + 1:], V[i, k + 1:] = p[-1], v[-1]
    return Data(dt, flights, sources, np.array([r[0] for r in rows], int), Kn, T, P, V, R)


def _accel_integrals(data: Data, tau: np.ndarray, delay: float):
    """Per interval (n_seg, K_max, 3): int a and int (t_{k+1} - s) a ds, for per-axis tau (3,) and one delay."""
    dt, h = data.dt, data.dt / SUB
    n, Km = data.role.shape
    key = round(delay / h)
    u = data.cache.get(key)
    if u is None:
        u = np.zeros((n, Km * SUB, 3))
        for i in range(n):
            mid = data.t[i, 0] + h * (np.arange(data.K[i] * SUB) + 0.5)
            # commands before the segment's start were the autopilot's, not u: zero (u_at does that)
            u[i, :len(mid)] = data.flights[data.seg_flight[i]].u_at(mid - delay)
        data.cache[key] = u
    A = u * h
    for t in np.unique(tau[tau > 0]):
        ax = np.where(tau == t)[0]
        al = np.exp(-h / t)
        a = scipy.signal.lfilter([0.0, 1.0 - al], [1.0, -al], u[:, :, ax], axis=1)  # a at each fine step's start
        A[:, :, ax] += (a - u[:, :, ax]) * t * (1.0 - al)
    A = A.reshape(n, Km, SUB, 3)
    lever = dt - h * (np.arange(SUB) + 0.5)  # t_{k+1} - s at the fine midpoints
    return A.sum(axis=2), np.einsum("nksa,s->nka", A, lever)


def residuals(data: Data, tau, delay) -> tuple[np.ndarray, np.ndarray]:
    """One-step residuals of the model (tau (3,) or scalar, 0 = no lag; delay (3,) or scalar, s).

    Returns (w (n, 3, 2) in (p, v) per axis, roles (n,))."""
    tau = np.broadcast_to(np.asarray(tau, float), (3,))
    delay = np.broadcast_to(np.asarray(delay, float), (3,))
    n, Km = data.role.shape
    w = np.zeros((n, Km, 3, 2))
    for d in np.unique(delay):
        ax = np.where(delay == d)[0]
        dv, dp = _accel_integrals(data, tau, float(d))
        wp = data.p[:, 1:] - data.p[:, :-1] - data.v[:, :-1] * data.dt - dp
        wv = data.v[:, 1:] - data.v[:, :-1] - dv
        w[:, :, ax, 0] = wp[:, :, ax]
        w[:, :, ax, 1] = wv[:, :, ax]
    return w[data.valid], data.roles()


def _scores(data: Data, tau: np.ndarray, delay: float, H: int) -> dict:
    """RMS of the H-step velocity prediction error per axis, on the fit and the held-out part -> {role: (3,)}."""
    dv, _ = _accel_integrals(data, tau, delay)
    n, Km = data.role.shape
    if Km < H:
        return {"fit": np.full(3, np.inf), "held": np.full(3, np.inf)}
    c = np.concatenate([np.zeros((n, 1, 3)), np.cumsum(dv, axis=1)], axis=1)
    e = data.v[:, H:] - data.v[:, :-H] - (c[:, H:] - c[:, :-H])  # (n, Km - H + 1, 3), from interval k
    k = np.arange(Km - H + 1)[None, :]
    ok = k <= (data.K[:, None] - H)
    role = data.role[:, :Km - H + 1]
    out = {}
    for r in ("fit", "held"):
        m = ok & (role == r)
        out[r] = np.sqrt((e[m] ** 2).sum(axis=0) / max(int(m.sum()), 1)) if m.any() else np.full(3, np.inf)
    return out


@dataclass
class AxisModel:
    """The identified model of one paper axis."""

    axis: str
    model: str  # one of MODELS
    tau_s: float  # 0 without lag
    delay_s: float
    scores: dict = field(default_factory=dict)  # model -> {"tau_s", "delay_s", "fit", "held"} (RMS, m/s)
    window_steps: int = 1
    excitation: float = 0.0  # standard deviation of the command on this axis, m/s^2


MIN_EXCITATION = 0.05  # m/s^2: below it an axis was not excited and its model is not identified


def command_per_interval(data: Data) -> np.ndarray:
    """The mean commanded acceleration of each sampled interval, (n, 3), paper axes (m/s^2)."""
    return _accel_integrals(data, np.zeros(3), 0.0)[0][data.valid] / data.dt


def excitation(data: Data, axis: int) -> float:
    """Standard deviation of the commanded acceleration on one axis over the sampled intervals (m/s^2)."""
    u = command_per_interval(data)[:, axis]
    return float(np.std(u)) if len(u) else 0.0


def fit_axes(data: Data, H: int = 1) -> list[AxisModel]:
    """Grid over (tau, delay), refine tau, and pick each axis's model on the held-out data (module docstring)."""
    h = data.dt / SUB
    delays = np.arange(0.0, MAX_DELAY_S + 1e-9, 2 * h)  # refined to h around the best below
    fit = np.empty((len(TAUS), len(delays), 3))
    for j, d in enumerate(delays):
        for i, tau in enumerate(TAUS):
            fit[i, j] = _scores(data, np.full(3, tau), float(d), H)["fit"]

    def refine(i_ax: int, j: int, i0: int) -> float:
        """Bounded 1-D minimisation of the fit score over tau around grid point i0 (> 0), delay index j."""
        lo = TAUS[max(i0 - 1, 1)]
        hi = TAUS[min(i0 + 1, len(TAUS) - 1)]

        def f(tau):
            t3 = np.full(3, tau)
            return _scores(data, t3, float(delays[j]), H)["fit"][i_ax]

        r = scipy.optimize.minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
        return float(r.x) if r.fun <= fit[i0, j, i_ax] else float(TAUS[i0])

    out = []
    for a, name in enumerate(AXES):
        def finer(tau: float, d: float, a: int = a) -> float:
            """The delay one fine step either side of d if that fits better (tau fixed)."""
            t3 = np.zeros(3)
            t3[a] = tau
            return min((x for x in (d - h, d, d + h) if x >= 0),
                       key=lambda x: _scores(data, t3, x, H)["fit"][a])

        cand = {"di": (0.0, 0.0)}
        j = int(np.argmin(fit[0, :, a]))
        cand["di+delay"] = (0.0, finer(0.0, float(delays[j])))
        i = 1 + int(np.argmin(fit[1:, 0, a]))
        cand["lag"] = (refine(a, 0, i), 0.0)
        ii, jj = np.unravel_index(np.argmin(fit[1:, :, a]), fit[1:, :, a].shape)
        i, j = int(ii), int(jj)
        tau = refine(a, j, i + 1)
        cand["lag+delay"] = (tau, finer(tau, float(delays[j])))
        scores = {}
        for m, (tau, d) in cand.items():
            t3 = np.zeros(3)
            t3[a] = tau
            s = _scores(data, t3, d, H)
            scores[m] = {"tau_s": tau, "delay_s": d, "fit": float(s["fit"][a]), "held": float(s["held"][a])}
        best = min(MODELS, key=lambda m: scores[m]["held"])
        for m in sorted(MODELS, key=lambda m: COMPLEXITY[m]):  # simplest first
            if COMPLEXITY[m] < COMPLEXITY[best] and scores[m]["held"] <= (1 + PARSIMONY) * scores[best]["held"]:
                best = m
                break
        exc = excitation(data, a)
        if exc < MIN_EXCITATION:  # nothing to tell the models apart: keep the paper's
            best = "di"
        out.append(AxisModel(axis=name, model=best, tau_s=scores[best]["tau_s"], delay_s=scores[best]["delay_s"],
                             scores=scores, window_steps=H, excitation=exc))
    return out
