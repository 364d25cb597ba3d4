"""The DataFlash reader: `read_dataflash`, an ArduPilot .bin -> Flight (offboard/identify/readers/flight.py).

ArduPilot .bin (pymavlink DFReader). Setpoints: GUIP, the guided-mode target written when a
setpoint arrives, Type 5 (SubMode::Accel) carrying the acceleration target aX, aY, aZ. GUIP is
north-east-UP in ArduCopter 4.x (pZ > 0 in the air); the reader checks this against the
position targets and the estimate. Estimate: XKF1 of the primary EKF core (XKF4 PI; 10 Hz). Truth: SIM2
(position and velocity from the simulator, 400 Hz), moved onto the EKF origin (ORGN) with the
absolute SIM position.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from offboard.errors import ConfigError
from offboard.identify.readers.flight import (
    Flight,
    States,
    flat_offset_ned,
    flight_in_air,
    ned_to_paper,
    piecewise_setpoints,
)


def read_dataflash(path: Path, name: str) -> Flight:
    from pymavlink import DFReader

    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    except Exception as exc:
        raise ConfigError(f"{name}: cannot read as an ArduPilot DataFlash log ({exc}); give a complete "
                          ".bin file") from None
    guip, est, sim2, sim, orgn, primary = [], [], [], [], None, []
    while True:
        try:
            m = log.recv_match(type=["GUIP", "XKF1", "XKF4", "SIM2", "SIM", "ORGN"])
        except Exception:
            break
        if m is None:
            break
        typ = m.get_type()
        t = m.TimeUS / 1e6
        if typ == "GUIP":
            guip.append((t, int(m.Type), m.pZ, m.aX, m.aY, m.aZ))
        elif typ == "XKF1":
            est.append((t, m.PN, m.PE, m.PD, m.VN, m.VE, m.VD, m.C))
        elif typ == "XKF4" and hasattr(m, "PI"):
            primary.append(int(m.PI))
        elif typ == "SIM2":
            sim2.append((t, m.PN, m.PE, m.PD, m.VN, m.VE, m.VD))
        elif typ == "SIM":
            sim.append((t, m.Lat, m.Lng, m.Alt))
        elif typ == "ORGN" and m.Type == 0:
            orgn = (m.Lat, m.Lng, m.Alt)
    if not est:
        raise ConfigError(f"{name}: no XKF1 (EKF3 estimate) in this DataFlash log; identification needs it")
    core = int(np.bincount(primary).argmax()) if primary else 0  # the EKF core the vehicle flew on (XKF4 PI)
    E = np.array([e for e in est if e[7] == core] or est)
    estimate = States(E[:, 0], ned_to_paper(E[:, 1:4]), ned_to_paper(E[:, 4:7]))
    notes = [f"estimate: XKF1 of EKF core {core}" + (" (the primary, XKF4 PI)" if primary else " (assumed)")]
    ACCEL = 5  # ModeGuided::SubMode::Accel
    POS = 2
    # GUIP frame: north-east-up in ArduCopter 4.x; check with the position targets against the estimate
    G = np.array(guip).reshape(-1, 6)
    up = True
    pos_rows = G[G[:, 1] == POS] if len(G) else G
    if len(pos_rows):
        pd = np.interp(pos_rows[:, 0], E[:, 0], E[:, 3])
        air = pd < -1.0
        if np.any(air):
            up = bool(np.median(pos_rows[air, 2]) > 0)
    notes.append(f"GUIP read as north-east-{'up' if up else 'down'}"
                 f"{' (checked against the position targets)' if len(pos_rows) else ' (assumed)'}")
    ev = []
    for t, typ, _pz, ax, ay, az in G:
        ned = np.array([ax, ay, -az if up else az])
        ev.append((t, int(typ) == ACCEL, ned_to_paper(ned)[0]))
    sp_t, sp_u, segs = piecewise_setpoints([e[0] for e in ev], [e[1] for e in ev], [e[2] for e in ev], midpoint=False)
    truth = None
    if sim2:
        S = np.array(sim2)
        keep = np.concatenate([[True], np.diff(S[:, 0]) > 0])
        S = S[keep]
        p = S[:, 1:4].copy()
        known = bool(sim) and orgn is not None
        if known:
            A = np.array(sim)
            assert orgn is not None  # known implies it
            abs_ned = np.array([flat_offset_ned(orgn[0], orgn[1], orgn[2], lat, lon, alt)
                                for _, lat, lon, alt in A])
            rel = np.column_stack([np.interp(A[:, 0], S[:, 0], S[:, 1 + i]) for i in range(3)])
            off = np.median(abs_ned - rel, axis=0)
            p += off
            notes.append("SIM2 truth moved onto the EKF origin by (N, E, D) = "
                         f"({off[0]:.3f}, {off[1]:.3f}, {off[2]:.3f}) m (SIM's absolute position vs ORGN)")
        else:
            notes.append("SIM2 truth origin unknown (no SIM/ORGN): E's position part is not meaningful")
        truth = States(S[:, 0], ned_to_paper(p), ned_to_paper(S[:, 4:7]), origin_known=known)
    return flight_in_air(name, "dataflash", sp_t, sp_u, segs, estimate, truth, 0.0, notes)

