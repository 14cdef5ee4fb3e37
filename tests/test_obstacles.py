"""Obstacles: motion laws, footprints, signed distances."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_runtime.obstacles import Obstacle


def test_constant_velocity_holds_until_t_start() -> None:
    ob = Obstacle(
        0, "circle", (0.5, 0.5), 2.0, path=np.array([[1.0, 2.0]]), velocity=(0.3, -0.1), t_start=2.0
    )
    assert np.allclose(ob.position_at(0.0), [1.0, 2.0])
    assert np.allclose(ob.position_at(2.0), [1.0, 2.0])
    assert np.allclose(ob.position_at(4.0), [1.6, 1.8])
    assert np.allclose(ob.velocity_at(1.0), [0.0, 0.0])
    assert np.allclose(ob.velocity_at(3.0), [0.3, -0.1])


def test_waypoint_path_at_speed_then_stops() -> None:
    path = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    ob = Obstacle(1, "box", (0.2, 0.1), 1.0, path=path, speed=0.5)
    assert np.allclose(ob.position_at(4.0), [2.0, 0.0])
    assert np.allclose(ob.velocity_at(4.0), [0.5, 0.0])
    assert np.allclose(ob.position_at(8.0), [3.0, 1.0])
    assert np.allclose(ob.velocity_at(8.0), [0.0, 0.5])
    assert np.allclose(ob.position_at(100.0), [3.0, 4.0])
    assert np.allclose(ob.velocity_at(100.0), [0.0, 0.0])


def test_circle_distance_exact_and_signed() -> None:
    ob = Obstacle(0, "circle", (1.0, 1.0), 1.0, path=np.array([[2.0, 0.0]]))
    assert ob.distance(np.array([5.0, 0.0]), 0.0) == pytest.approx(2.0)
    assert ob.distance(np.array([2.5, 0.0]), 0.0) == pytest.approx(-0.5)
    assert ob.footprint(0.0).area == pytest.approx(math.pi, rel=0.01)
    assert ob.bounding_radius() == 1.0


def test_rotated_box_distance_and_footprint() -> None:
    ob = Obstacle(0, "box", (1.0, 0.5), 1.0, heading=math.pi / 2, path=np.array([[0.0, 0.0]]))
    # long axis now along y
    assert ob.distance(np.array([0.0, 1.5]), 0.0) == pytest.approx(0.5)
    assert ob.distance(np.array([1.5, 0.0]), 0.0) == pytest.approx(1.0)
    assert ob.distance(np.array([0.0, 0.0]), 0.0) == pytest.approx(-0.5)
    assert ob.distance(np.array([1.5, 2.0]), 0.0) == pytest.approx(math.hypot(1.0, 1.0))
    assert ob.footprint(0.0).area == pytest.approx(2.0)
    assert ob.bounding_radius() == pytest.approx(math.hypot(1.0, 0.5))


@settings(max_examples=100, deadline=None)
@given(
    shape=st.sampled_from(["circle", "ellipse", "box"]),
    a=st.floats(0.1, 2.0),
    b=st.floats(0.1, 2.0),
    heading=st.floats(-math.pi, math.pi),
    px=st.floats(-4.0, 4.0),
    py=st.floats(-4.0, 4.0),
)
def test_distance_agrees_with_footprint(shape, a, b, heading, px, py) -> None:
    size = (a, a) if shape == "circle" else (a, b)
    ob = Obstacle(
        3, shape, size, 1.0, heading=heading, path=np.array([[0.5, -0.5]]), velocity=(0.2, 0.1)
    )
    t = 1.5
    poly = ob.footprint(t)
    p = np.array([px, py])
    d = ob.distance(p, t)
    ref = poly.exterior.distance(shapely.Point(p))
    ref = -ref if poly.contains(shapely.Point(p)) else ref
    tol = 0.01 * max(a, b)  # circles and ellipses are polygons of 48 vertices in the footprint
    assert d == pytest.approx(ref, abs=tol)
    verts = ob.vertices_at(t) - ob.position_at(t)
    assert np.all(np.hypot(verts[:, 0], verts[:, 1]) <= ob.bounding_radius() + 1e-9)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="unknown shape"):
        Obstacle(0, "torus", (1.0, 1.0), 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="size"):
        Obstacle(0, "box", (0.0, 1.0), 1.0)
    with pytest.raises(ValueError, match="height"):
        Obstacle(0, "box", (1.0, 1.0), 0.0)


@pytest.mark.parametrize("shape", ["circle", "ellipse", "box"])
def test_distances_are_distance_of_every_point_to_the_bit(shape: str) -> None:
    """The metrics measure every agent at once (`distances`); the values are `distance`'s."""
    path = np.array([[0.0, 0.0], [4.0, 1.0]])
    ob = Obstacle(0, shape, (0.6, 0.3), 1.0, heading=0.4, path=path, speed=0.5)
    points = np.random.default_rng(1).uniform(-2.0, 4.0, size=(200, 2))
    for t in (0.0, 1.3, 20.0):
        expected = [ob.distance(p, t) for p in points]
        got = ob.distances(points, t)
        assert got.tolist() == expected
        assert (got < 0).any() and (got > 0).any()


def test_obstacle_distances_take_the_nearest_body_in_3d() -> None:
    from swarm_runtime.metrics import obstacle_distances

    low = Obstacle(0, "ellipse", (0.5, 0.25), 1.0, path=np.array([[0.0, 0.0]]))
    far = Obstacle(1, "circle", (0.5, 0.5), 3.0, path=np.array([[5.0, 0.0]]))
    truth = {3: np.array([0.0, 0.0, 1.3, 0.0, 0.0, 0.0]), 7: np.array([4.0, 0.0, 1.0])}
    d = obstacle_distances([low, far], truth, 0.0)
    assert d is not None and set(d) == {3, 7}
    assert d[3] == pytest.approx(0.3)  # above the low one's top, inside its footprint
    assert d[7] == pytest.approx(0.5)  # beside the tall one: its footprint's distance
    assert obstacle_distances([], truth, 0.0) is None
