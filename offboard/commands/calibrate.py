"""`offboard calibrate`: one command from a vehicle to its certified tube.

`offboard calibrate --connect URL` flies the excitation inside a safe box (as `identify --connect`: doublets on
each axis, cut short before they leave ±--box), identifies each axis's model, W and (where the vehicle has a
truth log) E, chooses K and K_f per axis by the largest guaranteed margin (offboard/identify/gains.py), and
writes the vehicle's profile: the scenario with those gains and a [vehicle] section saying who it was made on
(autopilot, system id, board, firmware, airframe and the parameters that shape the response). `offboard fly
--connect URL` then finds it. It prints a certificate: what is guaranteed, the tightest X the tube guarantees per
axis, and whether the scenario's X fits.

`offboard calibrate --update FLIGHT.tlog [--profile FILE]` folds a flight flown with the profile into its W (the
box of W and of that flight's one-step residuals under the profile's model), chooses the gains again and
rewrites the profile.

Exit 0: a certified profile written; 1: calibrated, but no tube fits the scenario's X and U (the certificate
says what would; nothing is installed as the profile); 2: bad input; 3: the excitation flight failed.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import tomllib
from pathlib import Path

from offboard.errors import ConfigError

AXES = ("x", "y", "z")


def add_parser(subparsers) -> None:
    from offboard.commands.identify import add_excitation_options, add_fit_options

    p = subparsers.add_parser("calibrate", help="fly the excitation, identify, choose the gains: a vehicle's profile",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", default=None, metavar="URL",
                   help="the vehicle (udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, DEV,BAUD)")
    p.add_argument("--bundled-vehicle", choices=("px4", "ardupilot"), default=None,
                   help="calibrate the bundled simulated vehicle of this flavour instead (started here, in lockstep, "
                        "seed 0, with no disturbance: with --forces the profile adds the base's); how the bundled "
                        "profiles offboard/scenarios/bundled-*.toml are made")
    p.add_argument("--update", default=None, metavar="FLIGHT.tlog",
                   help="instead: fold this flight (flown with the profile) into the profile's W")
    p.add_argument("--profile", default=None, metavar="FILE",
                   help="with --update: the profile to update (default: the one `offboard fly` finds for the "
                        "flight's vehicle)")
    p.add_argument("--base", metavar="SCENARIO",
                   help="the scenario whose X, U, x0, Q, P, N the profile keeps (default: the paper's)")
    p.add_argument("--profile-out", default=None, metavar="FILE",
                   help="write the profile here (default: the profile folder, where `offboard fly` looks: "
                        "$TUBEFLIGHT_PROFILES or ~/.config/tubeflight/profiles)")
    p.add_argument("--forces", action="store_true",
                   help="the base's [disturbance] forces (wall pull, random) act on top of the vehicle in flight "
                        "(e.g. the demo's): W = the identified box ⊕ their set (box_plus_forces)")
    p.add_argument("--tlog", default=None, metavar="FILE",
                   help="the excitation flight's tlog (default: beside the profile, calibration-DATE.tlog)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the certificate")
    add_fit_options(p)
    g = p.add_argument_group("flying the excitation")
    add_excitation_options(g)
    # a real autopilot's lag and delay make the box check cut a doublet that the double integrator would keep inside
    # ±1 m; 1.5 m and three doublets per axis leave every axis enough excitation (offboard/identify/sufficiency.py)
    p.set_defaults(func=run, out=None, logs=[], same_flight=False, jitter_budget=False, box=1.5, doublets=3)


def _forces_lines(base) -> list[str]:
    """The base's forces as [disturbance] keys beside an identified box (box_plus_forces)."""
    d = base.disturbance
    lines = ["box_plus_forces = true   # W = the box above ⊕ the set of these forces (offboard/control/disturbance.py)"]
    if d.wall_normal is not None and d.wall_accel_max_mps2 > 0:
        if d.wall_axis is not None:
            lines += [f'wall_axis = "{d.wall_axis}"', f"wall_position_m = {d.wall_position_m!r}"]
        else:
            lines += [f"wall_normal = {[float(v) for v in d.wall_normal]}",
                      f"wall_point_m = {[float(v) for v in d.wall_point_m]}"]
        lines += [f"wall_accel_max_mps2 = {d.wall_accel_max_mps2!r}", f"wall_decay_m = {d.wall_decay_m!r}"]
    if d.random_accel_max_mps2 > 0:
        lines += [f"random_accel_max_mps2 = {d.random_accel_max_mps2!r}", f"random_hold_s = {d.random_hold_s!r}"]
    if len(lines) == 1:
        raise ConfigError("--forces: the base scenario's [disturbance] has no wall pull and no random force; drop "
                          "--forces or give a --base that has them")
    return lines


def insert_in_section(text: str, section: str, lines: list[str]) -> str:
    """``lines`` appended to ``[section]`` of a TOML text (before the next header)."""
    out: list[str] = []
    inside = done = False
    for ln in text.splitlines():
        if ln.strip().startswith("["):
            if inside and not done:
                while out and not out[-1].strip():
                    out.pop()
                out += lines + [""]
                done = True
            inside = ln.strip() == f"[{section}]"
        out.append(ln)
    if inside and not done:
        out += lines
    return "\n".join(out) + "\n"


def _default_paths(args, stamp: str) -> tuple[Path | None, Path]:
    from offboard.profiles import profile_dir

    out = Path(args.profile_out) if args.profile_out else None
    folder = out.parent if out is not None else profile_dir()
    tlog = Path(args.tlog) if args.tlog else folder / f"calibration-{stamp}.tlog"
    return out, tlog


def _boxes_text(sets: dict, digits: int) -> str:
    """Per axis the (p, v) box of a set ({"lower": [p, v], "upper": [p, v]}), ``digits`` significant digits."""
    def box(s: dict) -> str:
        (pl, vl), (pu, vu) = s["lower"][:2], s["upper"][:2]
        return f"p [{pl:.{digits}g}, {pu:.{digits}g}] v [{vl:.{digits}g}, {vu:.{digits}g}]"
    return "; ".join(f"{ax} {box(sets[ax])}" for ax in AXES)


def certificate(identity, ident, choice, path: Path | None, accepted: bool, weak=()) -> list[str]:
    """The certificate's lines (the module docstring says what it states); ``weak``: the axes the excitation did
    not excite enough to bound W (offboard/identify/sufficiency.py)."""
    chk = choice.check
    res = ident.result
    lines = [f"calibrated: {identity.describe()}"]
    ex = res.get("excitation") or {}
    if ex:
        lines.append(f"excitation: {ex.get('doublets_flown')} doublets flown within ±{ex.get('box_m'):g} m, "
                     f"{ex.get('doublets_cut')} cut short, largest excursion {ex.get('max_excursion_m', 0):.2f} m")
        lines += [f"  {c}" for c in ex.get("cut", [])]
    if identity.missing:
        lines.append(f"  parameters not read (not recorded): {', '.join(identity.missing)}")
    sm = res["scenario_model"]
    lines.append(f"model: {sm['kind']}, tau_s {sm['tau_s']}, delay_s {sm['delay_s']}")
    W = res["W"]["scenario"]
    if choice.scenario.disturbance.box_plus_forces:
        lines.append("W = the box below ⊕ the base's forces (wall pull, random), which the vehicle meets in flight")
    lines.append(f"W, one step (p m, v m/s): {_boxes_text(W, 4)}")
    if res.get("E"):
        lines.append(f"E, estimate - truth (p m, v m/s): {_boxes_text(res['E'], 3)}")
    else:
        lines.append("E: no truth in this flight, so the estimate is taken as exact (E = {0})")
    lines.append("gains, by the largest guaranteed margin (the worse of X's and U's room, each a share of its "
                 "half-width):")
    for ax in AXES:
        r = choice.rooms[ax]
        lines.append(f"  {ax}: K poles ({r['k_poles'][0]:g}, {r['k_poles'][1]:g}): X room "
                     f"{100 * r['state_room']:.0f} %, U room {100 * r['input_room']:.0f} %")
    kf = choice.kf_poles
    lines.append(f"  K_f poles {f'({kf[0]:g}, {kf[1]:g})' if kf else 'LQR'} on every axis")
    lo, hi = chk.get("guaranteed_x_lower"), chk.get("guaranteed_x_upper")
    sc = choice.scenario
    if lo is not None:
        lines.append("the tightest X the tube guarantees (x̄ ⊕ Z ⊕ (-E) at the reference, paper axes):")
        for i, ax in enumerate(AXES):
            s = slice(2 * i, 2 * i + 2)
            fits = bool(all(lo[s][k] > sc.x_lower[s][k] and hi[s][k] < sc.x_upper[s][k] for k in range(2)))
            lines.append(f"  {ax}: p [{lo[s][0]:.3g}, {hi[s][0]:.3g}] m, v [{lo[s][1]:.3g}, {hi[s][1]:.3g}] m/s; "
                         f"the scenario's X p [{sc.x_lower[2 * i]:g}, {sc.x_upper[2 * i]:g}], v "
                         f"[{sc.x_lower[2 * i + 1]:g}, {sc.x_upper[2 * i + 1]:g}]: "
                         + ("fits" if fits else "does NOT fit"))
    for ax in weak:
        f = res["excitation_check"][ax]
        lines.append(f"the excitation did NOT bound W on {ax} ({100 * f['used_share']:.0f} % of U used, "
                     f"{f['switches']} switches, {f['excited_s']:.1f} s excited: doublets cut short): the W above "
                     "is a lower bound, so the true tightest X is at least the one above; give a larger --box, or a "
                     "quieter estimate (an external pose)")
    if accepted:
        lines.append("guaranteed: for every one-step residual in W and estimate error in E, x̂ - x̄ stays in Z, so the "
                     "true state stays in X, with both controllers")
        lines.append(f"CERTIFIED: profile {path}; `offboard fly --connect URL` finds it")
    elif choice.accepted:
        lines.append("NOT certified: the excitation was too weak to trust W; nothing installed as the profile")
    else:
        lines.append(f"NOT certified: the design refuses ({chk.get('reason')}); nothing installed as the profile")
        from offboard.identify.check import feasibility_lines

        lines += [f"  {ln}" for ln in feasibility_lines(sc, chk)]
    return lines


def run(args) -> int:
    if args.update:
        from offboard.commands.calibrate_update import run_update

        return run_update(args)
    if args.bundled_vehicle:
        if args.connect:
            raise ConfigError("--bundled-vehicle: starts its own vehicle; drop --connect")
        import tempfile

        from offboard.processes.simulator import SimProcess

        with tempfile.TemporaryDirectory() as tmp, \
                SimProcess(autopilot=args.bundled_vehicle, seed=0, startup="instant",
                           extra=["--lockstep-timeout", "10"]) as sim:
            made_by = f"offboard calibrate --bundled-vehicle {args.bundled_vehicle}"
            return run(argparse.Namespace(**{**vars(args), "bundled_vehicle": None, "connect": sim.url,
                                             "made_by": made_by,
                                             "tlog": args.tlog or str(Path(tmp) / "calibration.tlog")}))
    if not args.connect:
        raise ConfigError("give --connect URL (the vehicle to calibrate), or --update FLIGHT.tlog")
    from offboard.control.scenario import parse_scenario
    from offboard.identify.excite import ExcitationFailed, fly_excitation, plan_from_args
    from offboard.identify.gains import choose_gains
    from offboard.identify.pipeline import identify_logs, json_default
    from offboard.identify.report import load_base
    from offboard.profiles import VehicleIdentity, profile_path
    from offboard.profiles.write import profile_text

    text, base_name, base = load_base(args.base)
    forces = _forces_lines(base) if args.forces else []
    now = datetime.datetime.now(datetime.UTC)
    stamp = now.strftime("%Y%m%d-%H%M%S")
    out, tlog = _default_paths(args, stamp)
    try:
        tlog.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{tlog.parent}: cannot make the folder ({exc.strerror}); give --profile-out FILE") from None
    plan = plan_from_args(args, base)
    try:
        flown = fly_excitation(args.connect, plan, str(tlog), args)
    except ExcitationFailed as exc:
        print(f"offboard calibrate: the excitation flight failed: {exc}", file=sys.stderr)
        return 3
    if not flown.get("identity"):
        raise ConfigError("the vehicle did not say who it is (no heartbeat identity): cannot make its profile")
    identity = VehicleIdentity(**flown["identity"])
    path = out if out is not None else profile_path(identity)
    fit_args = argparse.Namespace(**{**vars(args), "out": str(path), "allow_weak_excitation": True,
                                     "model_by": "w"})
    ident = identify_logs(fit_args, [str(tlog)], text, base_name, base, flown, write=False)
    weak = [ax for ax, f in ident.result["excitation_check"].items() if not f["sufficient"]]
    scen_text = insert_in_section(ident.text, "disturbance", forces) if forces else ident.text
    sc = parse_scenario(tomllib.loads(scen_text), path.name)
    choice = choose_gains(sc)
    made_by = (getattr(args, "made_by", None) or f"offboard calibrate --connect {args.connect}") + \
        (" --forces" if forces else "")
    vehicle = identity.as_vehicle_section(now.strftime("%Y-%m-%dT%H:%M:%SZ"), made_by)
    comments = ["chosen by `offboard calibrate`: per axis the K poles of the largest guaranteed margin (the worse "
                "of X's and U's room; offboard/identify/gains.py), then the first K_f the design accepts"]
    prof = profile_text(scen_text, choice.k_poles, choice.kf_poles, vehicle, comments, name=path.stem)
    accepted = choice.accepted and not weak
    written = path if accepted else path.with_suffix(".refused.toml")
    try:
        written.parent.mkdir(parents=True, exist_ok=True)
        written.write_text(prof, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{written}: cannot write the profile ({exc.strerror}); give --profile-out FILE") from None
    lines = certificate(identity, ident, choice, written, accepted, weak)
    if args.json:
        print(json.dumps({"certified": accepted, "profile": str(written), "tlog": str(tlog),
                          "identity": flown["identity"], "gains": choice.rooms,
                          "kf_poles": choice.kf_poles, "design": choice.check, "identify": ident.result,
                          "certificate": lines}, default=json_default))
    else:
        print("\n".join(lines))
    return 0 if accepted else 1
