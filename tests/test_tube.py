"""Tube model: builders, arc length, region, clearance, degenerate inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from tube_service.tube import Tube, TubeGeometryError, paper_dynamic_tube

BAND = (0.5, 2.5)


def test_straight_geometry() -> None:
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, BAND, 0.4)
    assert tube.length == pytest.approx(10.0)
    assert np.allclose(tube.effective_radii, 0.8)
    assert np.allclose(tube.point_at(2.5), [2.5, 0.0])
    assert np.allclose(tube.tangent_at(4.0), [1.0, 0.0])
    assert np.allclose(tube.normal_at(4.0), [0.0, 1.0])
    assert tube.project(np.array([3.3, 0.6])) == pytest.approx(3.3)
    assert tube.clearance(np.array([5.0, 0.0])) == pytest.approx(0.8)
    assert tube.clearance(np.array([5.0, 0.5])) == pytest.approx(0.3)
    assert tube.clearance(np.array([5.0, -1.0])) == pytest.approx(-0.2)
    assert tube.contains(np.array([5.0, 0.79]))
    assert not tube.contains(np.array([5.0, 0.81]))
    assert tube.polygon(effective=True).area == pytest.approx(16.0)
    assert tube.polygon(effective=False).area == pytest.approx(20.0)


def test_effective_radius_lower_bound() -> None:
    tube = Tube.straight((0.0, 0.0), (2.0, 0.0), 0.25, BAND, 0.4)
    assert np.allclose(tube.effective_radii, 0.2)  # max(R - r/2, r/2)


def test_arc_length_and_area() -> None:
    tube = Tube.arc((0.0, 0.0), 3.0, 0.0, math.pi / 2, 1.0, BAND, 0.4)
    assert tube.length == pytest.approx(3.0 * math.pi / 2, rel=1e-3)
    sector = 0.25 * math.pi * (3.8**2 - 2.2**2)
    assert tube.polygon().area == pytest.approx(sector, rel=2e-3)
    assert tube.contains(np.array([0.0, 3.0]) + 0.1)


def test_s_bend_is_level_at_both_ends() -> None:
    tube = Tube.s_bend((1.0, 1.0), 10.0, 2.0, 1.0, BAND, 0.4)
    assert np.allclose(tube.centreline[0], [1.0, 1.0])
    assert np.allclose(tube.centreline[-1], [11.0, 3.0])
    assert np.allclose(tube.tangent_at(0.0), [1.0, 0.0], atol=0.02)  # first chord
    assert np.allclose(tube.tangent_at(tube.length), [1.0, 0.0], atol=0.02)


def test_polyline_radius_profile_and_polygon_is_union_of_quads() -> None:
    tube = Tube.polyline(
        np.array([[0.0, 0.0], [4.0, 0.0], [7.0, 2.0], [10.0, 2.0]]), [0.8, 1.2, 1.0, 0.9], BAND, 0.4
    )
    # on the straight first segment the profile is linear between 0.8 (x=0) and 1.2 (x=4)
    first = (tube.centreline[:, 1] == 0.0) & (tube.centreline[:, 0] < 3.0)
    assert first.sum() >= 10
    assert np.allclose(tube.radii[first], 0.8 + 0.1 * tube.centreline[first, 0])
    # the corner is rounded: the centreline is smooth (no turn above 10 deg between segments)
    d = np.diff(tube.centreline, axis=0)
    ang = np.abs(np.arctan2(d[1:, 0] * d[:-1, 1] - d[1:, 1] * d[:-1, 0], (d[1:] * d[:-1]).sum(1)))
    assert np.degrees(ang.max()) < 10.0
    assert tube.radii[0] == pytest.approx(0.8) and tube.radii[-1] == pytest.approx(0.9)
    union = shapely.union_all(shapely.polygons(tube.quads(True)))
    assert tube.polygon().symmetric_difference(union).area < 1e-9


def test_with_centreline_keeps_radii() -> None:
    tube = Tube.straight((0.0, 0.0), (5.0, 0.0), 1.0, BAND, 0.4)
    moved = tube.with_centreline(tube.centreline + np.array([0.0, 0.3]), version=7)
    assert moved.version == 7
    assert np.array_equal(moved.radii, tube.radii)
    assert np.array_equal(moved.effective_radii, tube.effective_radii)
    with pytest.raises(TubeGeometryError, match="keep shape"):
        tube.with_centreline(tube.centreline[:-1], 1)


def test_degenerate_coincident_waypoints() -> None:
    with pytest.raises(TubeGeometryError, match="waypoints 1 and 2 coincide"):
        Tube.polyline(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), 1.0, BAND, 0.4)


@pytest.mark.parametrize("radius", [0.0, -0.5])
def test_degenerate_radius(radius: float) -> None:
    with pytest.raises(TubeGeometryError, match="radii must be > 0"):
        Tube.straight((0.0, 0.0), (3.0, 0.0), radius, BAND, 0.4)
    with pytest.raises(TubeGeometryError, match="radii must be > 0"):
        Tube(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([1.0, radius]), 0.5, 2.5, 0.4)


def test_degenerate_sharp_u_turn() -> None:
    hairpin = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 0.6], [0.0, 0.6]])
    with pytest.raises(TubeGeometryError, match="fold"):
        Tube.polyline(hairpin, 1.0, BAND, 0.4)
    with pytest.raises(TubeGeometryError, match="sharper than the effective radius"):
        Tube.arc((0.0, 0.0), 0.5, 0.0, math.pi, 1.0, BAND, 0.4)
    with pytest.raises(TubeGeometryError, match="reverses direction"):
        Tube(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]), np.ones(3), 0.5, 2.5, 0.4)


def test_other_bad_inputs() -> None:
    with pytest.raises(TubeGeometryError, match="altitude band"):
        Tube.straight((0.0, 0.0), (3.0, 0.0), 1.0, (2.0, 1.0), 0.4)
    with pytest.raises(TubeGeometryError, match="n >= 2"):
        Tube(np.array([[0.0, 0.0]]), np.ones(1), 0.5, 2.5, 0.4)
    with pytest.raises(TubeGeometryError, match="r_safe"):
        Tube.straight((0.0, 0.0), (3.0, 0.0), 1.0, BAND, 0.0)


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-1.0, 9.0), y=st.floats(-3.0, 5.0))
def test_clearance_sign_matches_containment(x: float, y: float) -> None:
    tube = Tube.s_bend((0.0, 0.0), 8.0, 2.0, 1.0, BAND, 0.4)
    p = np.array([x, y])
    c = tube.clearance(p)
    if c != 0.0:  # exactly on the boundary either answer is right
        assert (c > 0) == tube.contains(p)
    poly = tube.polygon()
    assert abs(c) == pytest.approx(poly.exterior.distance(shapely.Point(p)), abs=1e-9)


def test_point_project_roundtrip() -> None:
    tube = Tube.s_bend((0.0, 0.0), 8.0, 2.0, 1.0, BAND, 0.4)
    for s in np.linspace(0.0, tube.length, 17):
        assert tube.project(tube.point_at(s)) == pytest.approx(s, abs=1e-9)
        assert np.linalg.norm(tube.normal_at(s)) == pytest.approx(1.0)
        assert float(tube.normal_at(s) @ tube.tangent_at(s)) == pytest.approx(0.0, abs=1e-12)


def test_paper_dynamic_tube_matches_figures() -> None:
    tube, obstacles = paper_dynamic_tube()
    assert tube.length == pytest.approx(19.5, abs=0.01)
    assert np.allclose(tube.radii, 1.0) and np.allclose(tube.effective_radii, 0.8)
    assert len(obstacles) == 2 and all(o.shape == "ellipse" for o in obstacles)
    # they come from opposite sides, at 0.3 m/s
    sides = []
    for ob in obstacles:
        t_mid = ob.t_start + 5.0
        assert np.linalg.norm(ob.velocity_at(t_mid)) == pytest.approx(0.3)
        p0 = ob.position_at(0.0)
        s = tube.project(p0)
        sides.append(np.sign(float((p0 - tube.point_at(s)) @ tube.normal_at(s))))
    assert sides[0] == -sides[1]
