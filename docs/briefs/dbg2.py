import numpy as np, sys
from swarm_runtime.config.scenario import resolve
from tools.simulate import SwarmSimulation
from agents.planner import Planner
s = resolve(sys.argv[1], ["run.noise=false"] + sys.argv[2:])
sim = SwarmSimulation(s)
orig = Planner.step
log = []
def wrapped(self, inp):
    out = orig(self, inp)
    if out.diag.rung != 1 and len(log) < 15:
        log.append((round(inp.t,2), self.agent_id, out.diag.rung, out.diag.status[:100], out.diag.active, inp.hull.contains(inp.state[:3]), round(inp.hull.clearance(inp.state[:3]),3)))
    return out
Planner.step = wrapped
while not sim.done and sim.k < 300: sim.step()
for l in log: print(l)
