"""The one place where the project frame meets MAVLink's local frame, and type_mask bit-fiddling.

The project frame is ENU, z up (x east, y north, z up); MAVLink's LOCAL_NED is x north, y east,
z down. The map swaps x and y and negates z. It is linear and its own inverse, so one function
serves positions, velocities and accelerations in both directions; the two names exist so the
call sites say which way they convert.

SET_POSITION_TARGET_LOCAL_NED's type_mask is an *ignore* mask (a set bit means "ignore this field",
POSITION_TARGET_TYPEMASK in the MAVLink common set); the helpers below keep that inversion here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

# POSITION_TARGET_TYPEMASK bits (MAVLink common.xml).
X_IGNORE = 1
Y_IGNORE = 2
Z_IGNORE = 4
VX_IGNORE = 8
VY_IGNORE = 16
VZ_IGNORE = 32
AX_IGNORE = 64
AY_IGNORE = 128
AZ_IGNORE = 256
FORCE_SET = 512
YAW_IGNORE = 1024
YAW_RATE_IGNORE = 2048

POSITION_IGNORE = X_IGNORE | Y_IGNORE | Z_IGNORE
VELOCITY_IGNORE = VX_IGNORE | VY_IGNORE | VZ_IGNORE
ACCEL_IGNORE = AX_IGNORE | AY_IGNORE | AZ_IGNORE
ALL_BITS = 0xFFF  # the 12 defined bits; the field is uint16 and the rest are reserved

# ENU (x, y, z) -> NED (y, x, -z): a permutation with a sign flip, orthogonal and involutive.
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _convert(vec: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(vec, dtype=float)
    if arr.shape[-1] != 3:
        raise ValueError(f"expected (..., 3) vectors, got shape {arr.shape}")
    return arr @ _SWAP.T


def enu_to_ned(vec: ArrayLike) -> NDArray[np.float64]:
    """Project-frame (ENU) vectors (..., 3) to LOCAL_NED: positions, velocities or accels."""
    return _convert(vec)


def ned_to_enu(vec: ArrayLike) -> NDArray[np.float64]:
    """MAVLink LOCAL_NED vectors (..., 3) to the project frame (ENU)."""
    return _convert(vec)


def state_ned_to_enu(position_ned: ArrayLike, velocity_ned: ArrayLike) -> NDArray[np.float64]:
    """A LOCAL_POSITION_NED reading as the project's state x = [p; v] (6,)."""
    return np.concatenate([ned_to_enu(position_ned), ned_to_enu(velocity_ned)])


@dataclass(frozen=True)
class TargetFields:
    """Which fields of a position target are *used*, per axis (the inverse of the ignore mask)."""

    position: tuple[bool, bool, bool] = (False, False, False)
    velocity: tuple[bool, bool, bool] = (False, False, False)
    acceleration: tuple[bool, bool, bool] = (False, False, False)
    force: bool = False  # FORCE_SET: afx..afz are forces, not accelerations
    yaw: bool = False
    yaw_rate: bool = False


def _axes_to_bits(axes: tuple[bool, bool, bool], first_bit: int) -> int:
    return sum(first_bit << i for i, used in enumerate(axes) if not used)


def _bits_to_axes(mask: int, first_bit: int) -> tuple[bool, bool, bool]:
    return tuple(not (mask & (first_bit << i)) for i in range(3))  # type: ignore[return-value]


def encode_type_mask(fields: TargetFields) -> int:
    """The ignore mask that makes a receiver use exactly `fields`."""
    mask = _axes_to_bits(fields.position, X_IGNORE)
    mask |= _axes_to_bits(fields.velocity, VX_IGNORE)
    mask |= _axes_to_bits(fields.acceleration, AX_IGNORE)
    mask |= FORCE_SET if fields.force else 0
    mask |= 0 if fields.yaw else YAW_IGNORE
    mask |= 0 if fields.yaw_rate else YAW_RATE_IGNORE
    return mask


def decode_type_mask(mask: int) -> TargetFields:
    """The fields a sender asked us to use; reserved bits above bit 11 are ignored."""
    return TargetFields(
        position=_bits_to_axes(mask, X_IGNORE),
        velocity=_bits_to_axes(mask, VX_IGNORE),
        acceleration=_bits_to_axes(mask, AX_IGNORE),
        force=bool(mask & FORCE_SET),
        yaw=not mask & YAW_IGNORE,
        yaw_rate=not mask & YAW_RATE_IGNORE,
    )


def type_mask(position: bool = True, velocity: bool = True, acceleration: bool = True) -> int:
    """The usual whole-vector mask: use (all three axes of) the chosen groups, ignore yaw."""
    return encode_type_mask(
        TargetFields(
            position=(position,) * 3,  # type: ignore[arg-type]
            velocity=(velocity,) * 3,  # type: ignore[arg-type]
            acceleration=(acceleration,) * 3,  # type: ignore[arg-type]
        )
    )
