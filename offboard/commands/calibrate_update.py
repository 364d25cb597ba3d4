"""`offboard calibrate --update FLIGHT.tlog`: fold a flight flown with a profile into the profile's W.

The flight's one-step residuals under the profile's own model (its tau and delay per axis; the state estimate,
as the controller saw it) give a box per axis, widened by --margin of its half-width; the profile's W box becomes
the smallest box holding both. The gains are chosen again on the new W (offboard/identify/gains.py), and the
profile is rewritten with its [vehicle] section kept (calibrated: now; made_by: what was folded in). A flight
with nothing outside the old W leaves it as it was.
"""

from __future__ import annotations

import datetime
import re
import tomllib
from pathlib import Path

import numpy as np

from offboard.errors import ConfigError

AXES = ("x", "y", "z")


def _identity_from_tlog(path: str):
    """The vehicle of a flight's tlog: its HEARTBEAT (system, autopilot) and AUTOPILOT_VERSION (uid)."""
    from offboard.link.receive import autopilot_flavour
    from offboard.logs import read_tlog
    from offboard.profiles import VehicleIdentity

    system, autopilot, uid = 0, "", 0
    for m in read_tlog(path, ["HEARTBEAT", "AUTOPILOT_VERSION"]):
        if m.get_srcSystem() == 255 or m.get_srcComponent() != 1:
            continue
        if m.get_type() == "HEARTBEAT" and not system:
            system = m.get_srcSystem()
            autopilot = autopilot_flavour(m.autopilot)
        elif m.get_type() == "AUTOPILOT_VERSION":
            uid = int(m.uid)
    if not system:
        raise ConfigError(f"--update {path}: no vehicle HEARTBEAT in this tlog; give the flight's own tlog")
    return VehicleIdentity(autopilot=autopilot, system_id=system, uid=uid)


def run_update(args) -> int:
    from offboard.control.scenario import load_scenario, parse_scenario
    from offboard.identify import fit
    from offboard.identify.gains import choose_gains
    from offboard.identify.readers import read_flight
    from offboard.identify.report import vector_text
    from offboard.profiles import find_profile
    from offboard.profiles.store import bundled_path
    from offboard.profiles.write import profile_text

    if args.connect:
        raise ConfigError("--update: folds a flown flight into a profile; drop --connect")
    if args.profile:
        path = Path(args.profile)
    else:
        found = find_profile(_identity_from_tlog(args.update))
        if found is None:
            raise ConfigError(f"--update {args.update}: no profile for this flight's vehicle; give --profile FILE")
        if isinstance(found, str):
            raise ConfigError(f"--update: the vehicle flies the bundled profile {found}; copy it "
                              f"({bundled_path(found)}) and give --profile FILE")
        path = found
    sc = load_scenario(path)
    d = sc.disturbance
    if d.w_lower is None or d.w_upper is None or sc.vehicle is None:
        raise ConfigError(f"--profile {path}: not a vehicle profile (no identified W box or no [vehicle]); make one "
                          "with offboard calibrate --connect URL")
    flights = [read_flight(args.update)]
    data = fit.sample(flights, sc.dt, source="estimate", holdout="halves")
    if not data.valid.any():
        raise ConfigError(f"--update {args.update}: no intervals flown on acceleration setpoints in this tlog")
    w, _ = fit.residuals(data, sc.tau_s, sc.delay_s)  # (n, 3, 2)
    lo, hi = w.min(axis=0).reshape(6), w.max(axis=0).reshape(6)
    half = 0.5 * (hi - lo)
    lo, hi = lo - args.margin * half, hi + args.margin * half
    new_lo, new_hi = np.minimum(d.w_lower, lo), np.maximum(d.w_upper, hi)
    text = path.read_text(encoding="utf-8")
    text = re.sub(r"(?m)^w_lower\s*=.*$", f"w_lower = {vector_text(new_lo)}", text, count=1)
    text = re.sub(r"(?m)^w_upper\s*=.*$", f"w_upper = {vector_text(new_hi)}", text, count=1)
    grown = [f"{AXES[k // 2]} {'pv'[k % 2]}" for k in range(6)
             if new_lo[k] < d.w_lower[k] - 1e-12 or new_hi[k] > d.w_upper[k] + 1e-12]
    sc2 = parse_scenario(tomllib.loads(text), path.name)
    choice = choose_gains(sc2)
    veh = dict(sc.vehicle)
    veh["calibrated"] = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    veh["made_by"] = (veh.get("made_by", "") + f"; updated with {Path(args.update).name}").lstrip("; ")
    comments = [f"chosen again by `offboard calibrate --update` after folding in {Path(args.update).name}"]
    prof = profile_text(text, choice.k_poles, choice.kf_poles, veh, comments)
    if not choice.accepted:
        out = path.with_suffix(".refused.toml")
        out.write_text(prof, encoding="utf-8")
        print(f"offboard calibrate: with this flight folded in ({', '.join(grown) or 'nothing grew'}) the design "
              f"refuses ({choice.check.get('reason')}); the profile is kept as it was, the refused one is {out}")
        return 1
    path.write_text(prof, encoding="utf-8")
    print(f"profile {path} updated with {args.update}: W grew on {', '.join(grown) or 'nothing (it held the flight)'}"
          "; gains " + ", ".join(f"{ax} ({p[0]:g}, {p[1]:g})" for ax, p in zip(AXES, choice.k_poles, strict=True)))
    return 0
