#!/bin/bash
# usage: q.sh scenario [--set ...]
s=$1; shift
/work/main/.venv/bin/swarm simulate $s --json "$@" 2>/dev/null | python3 -c "import json,sys; m=json.load(sys.stdin); print({k:(round(v,3) if isinstance(v,float) else v) for k,v in m.items() if k in ('arrived','t_finish_s','solve_mean_ms','d_min_m','d_min_planned_m','min_boundary_clearance_m','collisions','tube_violations','fallbacks','min_obstacle_distance_m')})"
