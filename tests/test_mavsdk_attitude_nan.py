"""Why test_mavsdk_flies_offboard… once read roll = NaN: MAVSDK's "nothing received yet" value, not the sim's.

MAVSDK fills attitude_euler from ATTITUDE only (attitude_quaternion from ATTITUDE_QUATERNION, position from
LOCAL_POSITION_NED). Until its first ATTITUDE it returns NaN. The flight test used to wait for a finite position
and then read the attitude once; under load that read could fall between the first LOCAL_POSITION_NED and the
first ATTITUDE (20 ms apart at the sim's 25 Hz x2). Here the window is made wide on purpose: a first MAVSDK
session slows the link's ATTITUDE stream to 0.01 Hz (MAV_CMD_SET_MESSAGE_INTERVAL), a second, fresh session then
sees position and quaternion but no ATTITUDE for up to 100 sim seconds, and the ATTITUDE stream is restored 0.5 s
after the on-ground check has started. The check must wait for the attitude, not read a NaN.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from helpers import sim_from_flags

from offboard.processes.simulator import SimProcess

pytest.importorskip("mavsdk")
# mavsdk ships no type information (no stubs, no py.typed)
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # type: ignore[import-untyped]  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # type: ignore[import-untyped]  # noqa: E402


async def _session(sim: SimProcess, body) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{sim.remote_port}")
        system = await m.first_autopilot(timeout_s=15.0)
        assert system is not None
        await body(TelemetryAsync(system))


async def _scenario() -> None:
    from helpers import check_on_ground, until

    with sim_from_flags("--speedup", "2", "--quiet") as sim:
        async def slow_attitude(tel):
            await until(tel.attitude_euler, lambda a: math.isfinite(a.roll_deg))
            await tel.set_rate_attitude_euler(0.01)  # the sim keeps this per link (its remote address)

        async def fresh_client(tel):
            await until(tel.position_velocity_ned, lambda p: math.isfinite(p.position.down_m))
            await until(tel.attitude_quaternion, lambda q: math.isfinite(q.w))
            # the cause: a finite position and quaternion, and MAVSDK's attitude_euler still NaN
            assert math.isnan((await tel.attitude_euler()).roll_deg)

            async def restore():
                await asyncio.sleep(0.5)
                await tel.set_rate_attitude_euler(25.0)

            task = asyncio.create_task(restore())
            try:
                await check_on_ground(tel)  # the flight test's own check: waits for the first ATTITUDE
            finally:
                await task
            assert math.isfinite((await tel.attitude_euler()).roll_deg)

        await _session(sim, slow_attitude)
        await _session(sim, fresh_client)
        assert sim.proc is not None and sim.proc.poll() is None


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_on_ground_check_waits_for_the_first_attitude_instead_of_reading_mavsdk_nan():
    asyncio.run(asyncio.wait_for(_scenario(), 80))
