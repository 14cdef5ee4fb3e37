"""The point-mass vehicle process.

    python -m tools.mavlink_vehicle --url udpin:127.0.0.1:14540 --id 1 [--autopilot px4|ardupilot]
        [--v-max 1 --a-max 2] [--start x,y,z] [--rt-priority N]

--start is in the project frame (ENU, z up), converted once by agents.vehicles.frames, so a
launcher can start vehicle i where scenario agent i starts. The vehicle's local NED origin is the
project origin. SIGINT/SIGTERM end it cleanly; --duration ends it after that many seconds;
--exit-with-parent ends it when the process that started it is gone (a launcher that was
SIGKILLed leaves no vehicle behind: the vehicle has no bus on which to notice it otherwise).

Its arguments are parsed with argparse, as every process main's (swarm_runtime.node says why:
a launch spawns one vehicle per agent, and typer with rich takes ten times argparse's import).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from types import FrameType

from agents.vehicles.frames import enu_to_ned
from agents.vehicles.mavlink_bridge import open_mavlink2
from swarm_runtime.priority import PriorityError, range_problem, set_realtime
from tools.mavlink_vehicle.protocol import MavlinkVehicle
from tools.mavlink_vehicle.vehicle import Autopilot, VehicleCore, VehicleParams


def _vector(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("expected x,y,z")
    return parts[0], parts[1], parts[2]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m tools.mavlink_vehicle", description=__doc__)
    ap.add_argument("--url", default="udpin:127.0.0.1:14540", help="pymavlink connection URL")
    ap.add_argument("--id", type=int, default=1, help="MAVLink system id (1..255)")
    ap.add_argument("--autopilot", choices=[a.value for a in Autopilot], default="px4")
    ap.add_argument("--v-max", type=float, default=1.0, help="speed limit (m/s)")
    ap.add_argument("--a-max", type=float, default=2.0, help="acceleration limit (m/s^2)")
    ap.add_argument("--kp", type=float, default=1.5, help="position gain (1/s)")
    ap.add_argument("--kv", type=float, default=6.0, help="velocity gain (1/s)")
    ap.add_argument("--limit-shape", choices=["box", "norm"], default="box")
    ap.add_argument("--setpoint-timeout", type=float, default=0.5, help="offboard loss (s)")
    ap.add_argument("--start", type=_vector, default=(0.0, 0.0, 0.0), help="x,y,z (ENU, m)")
    ap.add_argument("--duration", type=float, default=None, help="exit after this many s")
    ap.add_argument(
        "--exit-with-parent", action="store_true", help="exit when the parent process is gone"
    )
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_RR at this priority")
    args = ap.parse_args(argv)
    if not 1 <= args.id <= 255:
        ap.error("--id must be in 1..255")
    if args.rt_priority and (problem := range_problem(args.rt_priority)):
        ap.error(problem)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.rt_priority:
        try:
            set_realtime(args.rt_priority)
        except PriorityError as exc:
            print(f"mavlink vehicle {args.id}: {exc}", file=sys.stderr)
            return 2
    params = VehicleParams(
        v_max=args.v_max,
        a_max=args.a_max,
        kp=args.kp,
        kv=args.kv,
        limit_shape=args.limit_shape,
        setpoint_timeout=args.setpoint_timeout,
    )
    core = VehicleCore(Autopilot(args.autopilot), params, tuple(enu_to_ned(args.start)))
    conn = open_mavlink2(args.url, source_system=args.id, source_component=1)
    boot = time.monotonic()
    vehicle = MavlinkVehicle(conn, core, system_id=args.id, boot_time=boot)
    stopping = False

    def _stop(_sig: int, _frame: FrameType | None) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    end = boot + args.duration if args.duration is not None else float("inf")
    parent = os.getppid() if args.exit_with_parent else None

    def _done() -> bool:
        # An orphan is re-parented (to init or a subreaper), so its parent id changes.
        orphaned = parent is not None and os.getppid() != parent
        return stopping or orphaned or time.monotonic() >= end

    print(
        f"mavlink vehicle {args.id} ({args.autopilot}) on {args.url}", file=sys.stderr, flush=True
    )
    try:
        vehicle.serve(time.monotonic, _done)
    finally:
        conn.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
