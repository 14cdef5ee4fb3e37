"""ENU <-> NED conversion and POSITION_TARGET_TYPEMASK helpers (agents/vehicles/frames.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.vehicles import frames
from agents.vehicles.frames import (
    TargetFields,
    decode_type_mask,
    encode_type_mask,
    enu_to_ned,
    ned_to_enu,
    state_ned_to_enu,
    type_mask,
)

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
vectors = arrays(np.float64, st.tuples(st.integers(1, 20), st.just(3)), elements=finite)
axes = st.tuples(st.booleans(), st.booleans(), st.booleans())


def test_axes_map_as_documented() -> None:
    # east -> NED y, north -> NED x, up -> NED -z
    assert np.array_equal(enu_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])
    assert np.array_equal(enu_to_ned([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])
    assert np.array_equal(enu_to_ned([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])
    assert np.array_equal(ned_to_enu([2.0, 3.0, -4.0]), [3.0, 2.0, 4.0])


@settings(max_examples=100, deadline=None)
@given(vectors)
def test_round_trip_both_ways(vec: np.ndarray) -> None:
    assert np.array_equal(ned_to_enu(enu_to_ned(vec)), vec)
    assert np.array_equal(enu_to_ned(ned_to_enu(vec)), vec)
    assert enu_to_ned(vec).shape == vec.shape


@settings(max_examples=100, deadline=None)
@given(vectors, vectors)
def test_conversion_is_linear_and_keeps_norms(a: np.ndarray, b: np.ndarray) -> None:
    """Velocities and accelerations convert like positions: the map is linear and orthogonal."""
    n = min(len(a), len(b))
    a, b = a[:n], b[:n]
    assert np.allclose(enu_to_ned(a + 2.0 * b), enu_to_ned(a) + 2.0 * enu_to_ned(b), atol=1e-6)
    assert np.allclose(np.linalg.norm(enu_to_ned(a), axis=1), np.linalg.norm(a, axis=1))


def test_altitude_is_up_positive_in_project_frame() -> None:
    state = state_ned_to_enu((1.0, 2.0, -1.5), (0.1, 0.2, -0.3))
    assert np.allclose(state, [2.0, 1.0, 1.5, 0.2, 0.1, 0.3])


def test_bad_shape_rejected() -> None:
    with pytest.raises(ValueError):
        enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError):
        enu_to_ned(np.zeros((4, 2)))


def test_known_masks_match_mavlink_practice() -> None:
    # The values MAVROS/PX4 examples use: position only 0b110111111000, velocity only
    # 0b110111000111, position+velocity+acceleration with yaw ignored 0b110000000000.
    assert type_mask(True, False, False) == 0b110111111000
    assert type_mask(False, True, False) == 0b110111000111
    assert type_mask(True, True, True) == 0b110000000000
    assert type_mask(False, False, True) == 0b110000111111


def test_mask_constants_match_pymavlink() -> None:
    from agents.vehicles.mavlink_bridge import mavlink2

    mav = mavlink2()
    for name in ("X", "Y", "Z", "VX", "VY", "VZ", "AX", "AY", "AZ", "YAW", "YAW_RATE"):
        assert getattr(frames, f"{name}_IGNORE") == getattr(
            mav, f"POSITION_TARGET_TYPEMASK_{name}_IGNORE"
        )
    assert mav.POSITION_TARGET_TYPEMASK_FORCE_SET == frames.FORCE_SET


def test_every_mask_round_trips() -> None:
    for mask in range(frames.ALL_BITS + 1):
        assert encode_type_mask(decode_type_mask(mask)) == mask


@settings(max_examples=200, deadline=None)
@given(axes, axes, axes, st.booleans(), st.booleans(), st.booleans())
def test_fields_round_trip(
    pos: tuple, vel: tuple, acc: tuple, force: bool, yaw: bool, rate: bool
) -> None:
    fields = TargetFields(pos, vel, acc, force, yaw, rate)
    mask = encode_type_mask(fields)
    assert 0 <= mask <= frames.ALL_BITS
    assert decode_type_mask(mask) == fields


def test_reserved_bits_are_ignored() -> None:
    assert decode_type_mask(0xF000 | type_mask(True, False, False)) == decode_type_mask(
        type_mask(True, False, False)
    )
