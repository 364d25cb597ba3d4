"""MAVSDK-Python 4.x (the native binding) flies the simulator as it would fly PX4 SITL.

The simulator runs as a real subprocess (`python -m sim`) on free loopback ports, twice real time; MAVSDK
listens where the sim sends (udpin) and answers to the sim's socket, exactly as with PX4 SITL on 14540.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from helpers import check_on_ground as _check_on_ground
from helpers import until as _until
from test_sim_mavlink_support import SimProcess

mavsdk = pytest.importorskip("mavsdk")
# mavsdk ships no type information (no stubs, no py.typed)
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # type: ignore[import-untyped]  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # type: ignore[import-untyped]  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # type: ignore[import-untyped]  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # type: ignore[import-untyped]  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # type: ignore[import-untyped]  # noqa: E402
from mavsdk.plugins.offboard import AccelerationNed  # type: ignore[import-untyped]  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState  # type: ignore[import-untyped]  # noqa: E402


async def _fly(sim: SimProcess) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{sim.remote_port}")
        system = await m.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK did not discover the simulated autopilot"
        assert await system.get_system_id() == 1
        tel, action, offboard, param = (TelemetryAsync(system), ActionAsync(system),
                                        OffboardAsync(system), ParamAsync(system))

        # telemetry: position, attitude, armed, flight mode, landed state
        await _check_on_ground(tel)
        pos = await _until(tel.position, lambda p: abs(p.latitude_deg - 47.397742) < 1e-5)
        assert abs(pos.absolute_altitude_m - 488.0) < 0.5
        assert await tel.armed() is False
        await _until(tel.flight_mode, lambda f: f == FlightMode.HOLD)
        await _until(tel.landed_state, lambda s: s == LandedState.ON_GROUND)

        # the parameter protocol through MAVSDK (PX4 bytewise int encoding)
        assert math.isclose(await param.get_param_float("COM_OF_LOSS_T"), 1.0, abs_tol=1e-6)
        assert await param.get_param_int("MAV_SYS_ID") == 1

        # starting offboard with no setpoint at all is refused by MAVSDK itself; we set one first
        await action.arm()
        await _until(tel.armed, lambda a: a is True)
        await action.takeoff()
        await _until(tel.position_velocity_ned, lambda p: p.position.down_m < -2.0, timeout=20)
        await _until(tel.flight_mode, lambda f: f == FlightMode.HOLD, timeout=20)
        await _until(tel.landed_state, lambda s: s == LandedState.IN_AIR)

        start = await tel.position_velocity_ned()
        await offboard.set_acceleration_ned(AccelerationNed(1.0, 0.0, 0.0))  # 1 m/s^2 north
        await offboard.start()
        await _until(tel.flight_mode, lambda f: f == FlightMode.OFFBOARD)
        moved = await _until(tel.position_velocity_ned,
                             lambda p: p.velocity.north_m_s > 0.8 and p.position.north_m > start.position.north_m + 0.5,
                             timeout=20)
        assert abs(moved.velocity.east_m_s) < 0.3 and abs(moved.position.down_m - start.position.down_m) < 0.5
        await offboard.set_acceleration_ned(AccelerationNed(-1.0, 0.0, 0.0))  # brake
        await _until(tel.position_velocity_ned, lambda p: p.velocity.north_m_s < 0.3, timeout=20)
        await offboard.stop()
        await _until(tel.flight_mode, lambda f: f == FlightMode.HOLD)

        await action.land()
        await _until(tel.landed_state, lambda s: s == LandedState.ON_GROUND, timeout=30)
        try:
            await action.disarm()  # may already be auto-disarmed (COM_DISARM_LAND)
        except Exception:
            pass
        await _until(tel.armed, lambda a: a is False, timeout=15)
        final = await tel.position_velocity_ned()
        assert abs(final.position.down_m) < 0.05 and final.position.north_m > start.position.north_m + 0.5


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_mavsdk_flies_offboard_acceleration_and_lands():
    with SimProcess("--speedup", "2", "--quiet") as sim:
        asyncio.run(asyncio.wait_for(_fly(sim), 100))
        assert sim.proc.poll() is None  # the vehicle survived the whole session
        assert sim.stop() == 0


async def _fly_ardupilot(tcp_port: int) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"tcpout://127.0.0.1:{tcp_port}")
        system = await m.first_autopilot(timeout_s=15.0)
        assert system is not None
        assert await system.autopilot_type() == Autopilot.ARDUPILOT
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        # ArduPilot streams only on request: MAVSDK asks with SET_MESSAGE_INTERVAL
        await tel.set_rate_position_velocity_ned(20.0)
        await tel.set_rate_landed_state(5.0)
        await _until(tel.position_velocity_ned, lambda p: math.isfinite(p.position.down_m))
        await _until(tel.flight_mode, lambda f: f == FlightMode.STABILIZED)  # copter STABILIZE at boot
        await action.arm()
        await _until(tel.armed, lambda a: a is True)
        await action.takeoff()  # MAVSDK: GUIDED, then MAV_CMD_NAV_TAKEOFF
        await _until(tel.position_velocity_ned, lambda p: p.position.down_m < -1.5, timeout=20)
        start = await tel.position_velocity_ned()
        await offboard.set_acceleration_ned(AccelerationNed(0.0, 1.0, 0.0))  # 1 m/s^2 east, in GUIDED
        await offboard.start()
        await _until(tel.flight_mode, lambda f: f == FlightMode.OFFBOARD)  # MAVSDK's name for GUIDED
        await _until(tel.position_velocity_ned,
                     lambda p: p.velocity.east_m_s > 0.8 and p.position.east_m > start.position.east_m + 0.5,
                     timeout=20)
        await offboard.stop()
        await _until(tel.flight_mode, lambda f: f != FlightMode.OFFBOARD)
        await action.land()
        await _until(tel.armed, lambda a: a is False, timeout=40)  # ArduPilot LAND disarms on touchdown
        final = await tel.position_velocity_ned()
        assert abs(final.position.down_m) < 0.05


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_mavsdk_flies_the_ardupilot_flavour_over_tcp():
    import socket

    from conftest import free_port

    tcp = free_port(socket.SOCK_STREAM)
    with SimProcess("--autopilot", "ardupilot", "--tcp", f"127.0.0.1:{tcp}", "--speedup", "2", "--quiet") as sim:
        asyncio.run(asyncio.wait_for(_fly_ardupilot(tcp), 100))
        assert sim.stop() == 0
