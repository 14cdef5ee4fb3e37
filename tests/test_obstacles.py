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
