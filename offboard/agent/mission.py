"""TubeMission: the flight `offboard fly` flies (the agent's default mission, see offboard.agent.protocols.Mission).

  1. the autopilot's own sequence (offboard.autopilots): readiness, arming retried while refused, take-off to
     the start point's height, OFFBOARD (PX4) / GUIDED (ArduPilot); an airborne vehicle is picked up instead;
  2. the transit: position setpoints on a carrot toward the start point x0 at <= transit_speed_mps, until the
     state lies in the controller's feasible set (the control task then starts the tube phase);
  3. the tube phase over the references (each held hold_s of vehicle time; one more may come at run time);
  4. the autopilot's own landing, the wait for the ground, the release (its disarm).
A start point farther than max_transit_m from the vehicle is refused (FlightRefused) before anything is armed.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING

import numpy as np

from offboard.errors import FlightRefused
from offboard.frames import paper_state_relative
from offboard.link.connection import LinkError
from offboard.vocab import Outcome, Phase

if TYPE_CHECKING:
    from offboard.agent.agent import Agent
    from offboard.agent.reader import State


class TubeMission:
    """Fly the tube MPC over the references (``fly``); answer each tube-phase boundary with one MPC step."""

    def step(self, agent: Agent, state: State, time_boot_ms: int):
        return agent.tube.step(state, time_boot_ms)

    async def fly(self, agent: Agent) -> None:
        link, cfg = agent.link, agent.cfg
        seq, deadline = await agent.start_up()
        v = link.vehicle
        if v.landed_state == 0:  # EXTENDED_SYS_STATE says whether it is in the air
            await agent.wait_until(lambda: v.landed_state != 0, 1.0, 2.0)
        airborne = agent.is_airborne()
        self.check_transit_distance(agent)  # FlightRefused: before anything is armed
        tube = agent.tube
        tube.prepare(paper_state_relative(agent.x0, agent.references[0]), agent.state)  # long before the control path
        if airborne:
            agent.report.airborne_start = True
            agent.event(f"vehicle already armed and in the air ({v.mode}): picking it up")
            agent.mark_ready()
            await seq.pick_up()
        else:
            agent.ground_d = float(agent.state.pos[2])
            await seq.prepare_arming(deadline)
            tries = await seq.arm(deadline)
            agent.report.arming_tries = tries
            agent.mark_ready()
            agent.event(f"armed ({tries} {'try' if tries == 1 else 'tries'}, "
                        f"{agent.report.ready_wall_s:.1f} s after start)")
            height = -(float(agent.x0_ned[2]) - agent.ground_d)
            await seq.take_off(height, float(agent.x0_ned[2]))
            await seq.enter_offboard()
        ok = await agent.wait_state(lambda s: link.vehicle.is_offboard(), 3.0, "mode switch")
        if not ok:
            raise LinkError(f"the vehicle did not enter {seq.offboard_mode} (mode {v.mode})")
        agent.reader.offboard_seen = True
        done = tube.done = asyncio.get_running_loop().create_future()
        if tube.prebuilt is None:  # (built before arming)
            tube.prebuilt = tube.make_controller(paper_state_relative(agent.x0, agent.references[0]))
        length = agent.control.start_transit()
        agent.phase = Phase.TRANSIT
        agent.event(f"{v.mode}: the MPC takes over once the state is in "
                    f"{'X̄_N' if cfg.controller == 'tube' else 'X_N'}; until then position setpoints toward x0 at "
                    f"NED {tuple(round(float(c), 3) for c in agent.x0_ned)} at <= {cfg.transit_speed_mps:g} m/s")
        limit = length / cfg.transit_speed_mps + cfg.transit_timeout_s
        ok = await agent.wait_state(lambda s: agent.phase != Phase.TRANSIT, limit, "transit to the start point")
        if not ok:
            raise LinkError(f"the state did not enter the controller's feasible set within {limit:.0f} s of transit")
        while not done.done():  # references may be added at run time (request_reference)
            await agent.wait_state(lambda s: done.done(), cfg.hold_s * len(agent.references) + 5.0,
                                   "tube phase")
        assert agent.report.tube_end_ms is not None  # set when the tube phase ends
        agent.event(f"tube phase done at t_boot = {agent.report.tube_end_ms / 1000:.2f} s")
        if not cfg.land:
            agent.event("holding the last reference with the MPC (no landing asked): Ctrl-C to stop")
            await asyncio.Event().wait()
        await agent.land_and_wait(LinkError)
        agent.report.outcome = Outcome.COMPLETED
        agent.report.message = "flight completed"

    @staticmethod
    def check_transit_distance(agent: Agent) -> None:
        """Refuse (before arming) a start point farther from the vehicle than max_transit_m."""
        pos = np.asarray(agent.state.pos, dtype=float)
        x0_ned = agent.x0_ned
        dist = float(np.linalg.norm(x0_ned - pos))
        if not dist <= agent.cfg.max_transit_m:
            raise FlightRefused(
                f"the start point x0 at NED {tuple(round(float(c), 2) for c in x0_ned)} m is {dist:.1f} m from "
                f"the vehicle (NED {tuple(round(float(c), 2) for c in pos)} m), more than --max-transit "
                f"{agent.cfg.max_transit_m:g} m: refusing before arming; move the start (--origin-ned) or allow "
                "more with --max-transit")
