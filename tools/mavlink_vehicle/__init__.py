"""A MAVLink 2 point-mass quadrotor that answers like PX4 (or ArduPilot Copter).

`vehicle` is the pure core (plant, tracking controller, mode and arming state machine),
`protocol` the MAVLink handling around it, and `python -m tools.mavlink_vehicle` the process.
`spawn_vehicle` starts that process (for launchers and tests); end it by its pid.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence


def spawn_vehicle(
    port: int,
    system_id: int = 1,
    autopilot: str = "px4",
    start: Sequence[float] = (0.0, 0.0, 0.0),
    extra_args: Sequence[str] = (),
    host: str = "127.0.0.1",
) -> subprocess.Popen[bytes]:
    """Start `python -m tools.mavlink_vehicle` listening on udpin:host:port; returns the Popen."""
    args = [
        sys.executable,
        "-m",
        "tools.mavlink_vehicle",
        "--url",
        f"udpin:{host}:{port}",
        "--id",
        str(system_id),
        "--autopilot",
        autopilot,
        "--start=" + ",".join(f"{float(v)!r}" for v in start),  # "=": it may start with "-"
        *extra_args,
    ]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
