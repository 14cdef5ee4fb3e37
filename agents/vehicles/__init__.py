"""Vehicles an agent can fly: frame conversion to MAVLink and the MAVLink bridge.

`frames` is the single place where the project frame (ENU, z up) meets MAVLink's LOCAL_NED.
"""
