import numpy as np, sys
from swarm_runtime.config.scenario import resolve
from tools.simulate import SwarmSimulation, truth_clearance
s = resolve(sys.argv[1], ["run.noise=false", "planner.activation_margin=0.05"] + sys.argv[2:])
sim = SwarmSimulation(s)
hulls = {}
orig = sim.tube.step
def wrapped(*a, **k):
    out = orig(*a, **k); hulls.clear(); hulls.update(out.hulls); hulls["trig"] = out.update.triggers; return out
sim.tube.step = wrapped
n = 0
while not sim.done and sim.k < 400:
    t = sim.snapshot.t
    rec = sim.step()
    for i, x in rec.truth.items():
        c = truth_clearance(sim.current_tube, x[:3])
        if c < -1e-3 and n < 25:
            h = hulls[i]
            print(f"t={t:.1f} agent {i} pos {x[:2].round(2)} v {x[3:5].round(2)} clr {c:.3f} hull_outside {h.outside} hull_ver {h.tube_version} tube_ver {sim.current_tube.version} hullclr {min(np.array(h.offsets)-np.array(h.normals)@x[:2]):.3f} trig {hulls['trig'].get(i)}")
            n += 1
