"""Paper axes (x, y, z up) about the reference <-> local NED (offboard.frames)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.frames import (
    ReferenceFrame,
    axis_to_ned,
    paper_accel_to_ned,
    paper_box_to_ned,
    paper_plane_to_ned,
    paper_state_relative,
)

finite = st.floats(-100, 100, allow_nan=False)


def test_axes_map_x_north_y_east_z_minus_down():
    f = ReferenceFrame((10.0, -3.0, -2.0))
    assert np.allclose(f.paper_position_to_ned([1.0, 0, 0]), [11.0, -3.0, -2.0])
    assert np.allclose(f.paper_position_to_ned([0, 1.0, 0]), [10.0, -2.0, -2.0])
    assert np.allclose(f.paper_position_to_ned([0, 0, 1.0]), [10.0, -3.0, -3.0])  # up is more negative down
    assert np.allclose(paper_accel_to_ned([0.1, -0.2, 0.5]), [0.1, -0.2, -0.5])


@settings(max_examples=50, deadline=None)
@given(st.lists(finite, min_size=6, max_size=6), st.lists(finite, min_size=3, max_size=3))
def test_state_round_trip(x, origin):
    f = ReferenceFrame(tuple(origin))
    p, v = f.paper_state_to_ned(x)
    assert np.allclose(f.ned_to_paper_state(p, v), x, atol=1e-9)


def test_state_order_is_paper_order():
    f = ReferenceFrame((0.0, 0.0, -2.0))
    x = f.ned_to_paper_state([0.5, 0.25, -2.5], [0.1, 0.2, -0.3])
    assert np.allclose(x, [0.5, 0.1, 0.25, 0.2, 0.5, 0.3])


def test_state_box_in_ned_swaps_z_bounds():
    f = ReferenceFrame((1.0, 2.0, -2.0))
    lo = [-5, -1, -0.5, -1, -0.2, -1]
    hi = [5, 1, 1, 1, 1, 1]
    nlo, nhi = f.paper_state_box_to_ned(lo, hi)
    # (north, east, down, v_n, v_e, v_d)
    assert np.allclose(nlo, [-4, 1.5, -3.0, -1, -1, -1])
    assert np.allclose(nhi, [6, 3.0, -1.8, 1, 1, 1])
    ulo, uhi = paper_box_to_ned([-1, -1, -0.5], [1, 1, 2])
    assert np.allclose(ulo, [-1, -1, -2]) and np.allclose(uhi, [1, 1, 0.5])


@settings(max_examples=50, deadline=None)
@given(st.lists(finite, min_size=6, max_size=6))
def test_ned_box_contains_exactly_the_mapped_states(x):
    f = ReferenceFrame((3.0, -1.0, -4.0))
    lo, hi = np.array([-5, -1, -0.5, -1, -0.2, -1.0]), np.array([5, 1, 1, 1, 1, 1.0])
    x = np.asarray(x) / 20.0
    inside = bool(np.all(x >= lo) and np.all(x <= hi))
    nlo, nhi = f.paper_state_box_to_ned(lo, hi)
    p, v = f.paper_state_to_ned(x)
    s = np.concatenate([p, v])
    assert bool(np.all(s >= nlo - 1e-12) and np.all(s <= nhi + 1e-12)) == inside


def test_wall_on_y_axis_maps_to_east_plane_with_normal_into_free_space():
    f = ReferenceFrame((0.0, 5.0, -2.0))
    point, normal = f.wall_to_ned("y", -0.8)
    assert np.allclose(point, [0.0, 4.2, -2.0]) and np.allclose(normal, [0, 1, 0])
    point, normal = f.wall_to_ned("z", -1.5)  # a floor 1.5 m below the reference: normal points up (-down)
    assert np.allclose(point, [0.0, 5.0, -0.5]) and np.allclose(normal, [0, 0, -1])
    p2, n2 = paper_plane_to_ned(f, [0, -0.8, 0], [0, 1, 0])
    assert np.allclose(p2, [0.0, 4.2, -2.0]) and np.allclose(n2, [0, 1, 0])
    with pytest.raises(ValueError):
        f.wall_to_ned("w", 1.0)
    assert axis_to_ned("z") == (2, -1.0)


def test_relative_state_shifts_positions_only():
    x = paper_state_relative([1, 2, 3, 4, 5, 6], [0.5, 1.0, -1.0])
    assert np.allclose(x, [0.5, 2, 2, 4, 6, 6])


def test_body_frd_to_ned_rotation():
    from offboard.frames import body_frd_to_ned

    assert np.allclose(body_frd_to_ned((1, 0, 0, 0), [1, 2, 3]), [1, 2, 3])
    c = np.cos(np.pi / 4)
    # yaw 90 deg (nose east): body forward is east
    assert np.allclose(body_frd_to_ned((c, 0, 0, c), [1, 0, 0]), [0, 1, 0], atol=1e-12)
    # roll 90 deg: body right points down
    assert np.allclose(body_frd_to_ned((c, c, 0, 0), [0, 1, 0]), [0, 0, 1], atol=1e-12)
