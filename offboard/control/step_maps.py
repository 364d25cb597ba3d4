"""The linear maps of a tube controller's step, built once per design (a mixin of TubeController).

QPBlock: one condensed QP (an axis, or the coupled 6-D model) with its solver. StepMaps._post_setup: the
post-processing of a step as one matrix P (the nominal trajectory, ū, u = ū_0 + K(x - x̄_0) and the margins
and gauges of x - x̄_0 to Z from the QPs' solutions). ActiveSetBatch: the step when every block's last active
set still holds, one product that replaces the QP solves (StepMaps._reused).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg  # type: ignore[import-not-found, import-untyped, unused-ignore]

from offboard.control.axis_design import AxisDesign
from offboard.control.design import TubeDesign
from offboard.control.prediction import ONE, PV9
from offboard.control.qp.problem import (
    CHECK_TOL,
    AffineMap,
    Array,
    QPBackend,
    build_qp,
    make_solver,
    prediction_matrices,
)
from offboard.control.step_result import StepLayout

__all__ = ["ActiveSetBatch", "QPBlock", "StepMaps"]


class QPBlock:
    """One QP block (an axis, or the coupled 6-D model) with its solver."""

    def __init__(self, a: AxisDesign, N: int, modified: bool, solver: str, eps: float):
        self.a = a
        # the blocks are contiguous in the full state and in u, in order: slices index fastest
        fi = a.full_index or a.state_index
        self.sx = slice(fi[0], fi[-1] + 1)
        self.su = slice(a.input_index[0], a.input_index[-1] + 1)
        assert list(range(9))[self.sx] == list(fi) and list(range(3))[self.su] == list(a.input_index)
        self.n, self.m = a.B.shape
        self.qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, a.X_bar.hrep(), a.U_bar.hrep(), a.X_f.hrep(), N,
                           Z=a.Z.hrep() if modified else None)
        self.solver: QPBackend = make_solver(self.qp, solver=solver, eps=eps)
        self.N = N
        self.nz = self.qp.C.shape[1]


class ActiveSetBatch:
    """The step when every block's last active set still holds: the blocks' active-set maps (z, checks) =
    M p + c composed with the post-processing, one product Q v with v = (x, 1) (ModifiedTubeMPC, p = x) or
    (x, 1, x̄_0) (TubeMPC, p = x̄_0): it holds the checks (all >= -CHECK_TOL: the maps hold) and
    out = P (x, 1, [x̄_0,] z) of the post-processing; Ql v is the lazy part Pl (x, 1, [x̄_0,] z). Each map's
    product with its block's columns of (P; Pl) is kept with the map, so a batch is assembled from parts."""

    def __init__(self, ctrl: StepMaps, maps: list[AffineMap]):
        blocks, nf, P = ctrl.blocks, ctrl.n_full, ctrl._Pall
        nzt = sum(b.nz for b in blocks)
        nck = sum(len(m.c) - m.nz for m in maps)
        ncol = nf + 1 if ctrl.modified else 2 * nf + 1
        top = np.zeros((nck, ncol))
        post = np.zeros((P.shape[0], ncol))
        post[:, :nf + 1] = P[:, :nf + 1]
        if not ctrl.modified:
            post[:, nf + 1:] = P[:, nf + 1:2 * nf + 1]
        zc = P.shape[1] - nzt  # where z starts in P's columns
        pc = 0 if ctrl.modified else nf + 1  # where p starts in v
        rc = 0
        for b, m in zip(blocks, maps, strict=True):
            comp = m.cache.get("post")
            if comp is None:
                Pb = P[:, zc:zc + b.nz]
                comp = m.cache["post"] = (Pb @ m.M[:m.nz], Pb @ m.c[:m.nz])
            sl = slice(pc + b.sx.start, pc + b.sx.stop)
            post[:, sl] += comp[0]
            post[:, nf] += comp[1]
            k = len(m.c) - m.nz
            top[rc:rc + k, sl] = m.M[m.nz:]
            top[rc:rc + k, nf] = m.c[m.nz:]
            rc += k
            zc += b.nz
        # one reduction for the checks, the margins and the gauges: k rows of L = len(b_Z) values, the first
        # k - 2 the negated checks (padded with a constant -1e300), then the margins, then the gauges
        L = len(ctrl._Zb)
        kc = -(-nck // L)
        ne = len(ctrl._P)
        Q = np.zeros((kc * L + ne, ncol))
        Q[nck:kc * L, nf] = -1e300
        Q[:nck] = -top
        Q[kc * L:] = post[:ne]
        self.Q: Array = Q
        self.Ql: Array = np.ascontiguousarray(post[ne:])
        self.L, self.k = L, kc + 2


class StepMaps:
    """The blocks' QPs, the post-processing product and the active-set batch of a controller."""

    modified: bool
    N: int
    n_full: int
    blocks: list[QPBlock]
    K: Array
    x_nominal: Array
    _lag: bool
    _batch: ActiveSetBatch | None
    _steady: bool

    def _post_setup(self, design: TubeDesign) -> None:
        """The post-processing of a step as one product: with v = (x, 1, z) (ModifiedTubeMPC: x̄_0 is part of
        z) or v = (x, 1, x̄_0, z) (TubeMPC), out = P v holds the nominal trajectory x̄_0..x̄_N (full and (p, v)),
        ū (N, 3), the unclipped u = ū_0 + K(x - x̄_0), and per facet of Z its margin A_Z (x - x̄_0) - b_Z and
        gauge A_Z (x - x̄_0) / b_Z."""
        N, nf = self.N, design.n_full
        nzt = sum(b.nz for b in self.blocks)
        zoff = np.concatenate([[0], np.cumsum([b.nz for b in self.blocks])]).astype(int)
        Sx0 = np.zeros((nf, nzt))  # x̄_0 = Sx0 z = z[ix0] (ModifiedTubeMPC)
        self._ix0 = np.zeros(nf, dtype=int)
        Su = np.zeros((3 * N, nzt))  # ū (N, 3) flattened = Su z
        for k, b in enumerate(self.blocks):
            off = int(zoff[k])
            if self.modified:
                Sx0[b.sx, off:off + b.n] = np.eye(b.n)
                self._ix0[b.sx] = off + np.arange(b.n)
                off += b.n
            for i in range(N):
                for j in range(b.m):
                    Su[3 * i + b.su.start + j, off + i * b.m + j] = 1.0
        A6 = scipy.linalg.block_diag(*[a.A for a in design.axes])
        B6 = scipy.linalg.block_diag(*[a.B for a in design.axes])
        Phi, Gam = prediction_matrices(A6, B6, N)  # (x̄_0..x̄_N) = Phi x̄_0 + Gam ū, eq. (7) stacked
        ZA = scipy.linalg.block_diag(*[b.a._ZA for b in self.blocks])  # unit-normal facets of Z
        self._Zb: Array = np.concatenate([b.a._Zb for b in self.blocks])
        K = self.K
        # columns: x, (x̄_0 for TubeMPC), z; x̄_0 = X0 (x̄_0 or z)
        nc = 2 * nf + 1 + nzt - (nf if self.modified else 0)  # columns: x, 1, (x̄_0 for TubeMPC), z
        X0m = np.zeros((nf, nc))  # x̄_0 = X0m v
        if self.modified:
            X0m[:, nf + 1:] = Sx0
        else:
            X0m[:, nf + 1:2 * nf + 1] = np.eye(nf)
        Um = np.zeros((3 * N, nc))
        Um[:, nc - nzt:] = Su
        Xm = np.zeros((nf, nc))
        Xm[:, :nf] = np.eye(nf)
        one = np.zeros(nc)
        one[nf] = 1.0
        xs = Phi @ X0m + Gam @ Um
        pv = xs.reshape(N + 1, nf, -1)[:, PV9].reshape((N + 1) * 6, -1) if self._lag else xs
        u = Um[:3] + K @ (Xm - X0m)
        ze = ZA @ (Xm - X0m)
        # margins to Z, gauges, then the eager outputs (see StepLayout); the trajectories are computed when read
        rows = [ze - self._Zb[:, None] * one, ze / self._Zb[:, None], u, Um[:3], pv[:6], xs[:2 * nf]]
        self._P: Array = np.ascontiguousarray(np.vstack(rows))
        self._Pl: Array = np.ascontiguousarray(np.vstack([xs, pv, Um] if self._lag else [xs, Um]))
        self._Pall: Array = np.vstack([self._P, self._Pl])
        self._nZ = len(self._Zb)
        self._nzt = nzt
        self._lay = StepLayout(N, nf, self._lag)

    def _reused(self, x: Array) -> tuple[Array, float, float, Array, Array] | None:
        """(out, margin, gauge, lazy, v) of the post-processing (see _post_setup; out without the margins and
        gauges; the trajectories are lazy @ v) at x when every block's last active set still holds, from one
        product (None: a block has no map or its active set changed)."""
        bt = self._batch
        if bt is None:
            maps = [b.solver.active_map for b in self.blocks]
            if not self._steady or any(m is None for m in maps):
                return None
            bt = self._batch = ActiveSetBatch(self, [m for m in maps if m is not None])
        v = np.concatenate([x, ONE]) if self.modified else np.concatenate([x, ONE, self.x_nominal])
        out = bt.Q @ v
        L, k = bt.L, bt.k
        red = out[:k * L].reshape(k, L).max(axis=1).tolist()
        if max(red[:-2]) <= CHECK_TOL:
            return out[k * L:], red[-2], red[-1], bt.Ql, v
        return None
