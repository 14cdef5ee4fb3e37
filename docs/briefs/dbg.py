import numpy as np, sys
from swarm_runtime.config.scenario import resolve
from tools.simulate import SwarmSimulation
from swarm_runtime.metrics import pair_distances
name = sys.argv[1] if len(sys.argv) > 1 else "paper-dynamic-12"
s = resolve(name, ["run.noise=false"] + sys.argv[2:])
sim = SwarmSimulation(s)
ids = sorted(sim.agents)
first = True
while not sim.done and sim.k < 500:
    snap = sim.snapshot
    P = np.array([snap.truth[i][:3] for i in ids])
    rec = sim.step()
    rungs = {i: sim.agents[i].planner.counters for i in ids}
    d = pair_distances(P, 2.0)
    iu = np.triu_indices(len(ids), 1)
    bad = np.where(d < 0.39)[0]
    if len(bad) and first:
        print("t", snap.t, "pairs", [(ids[iu[0][b]], ids[iu[1][b]], round(d[b],3)) for b in bad])
        for b in bad[:2]:
            i, j = ids[iu[0][b]], ids[iu[1][b]]
            print(" pos i", P[iu[0][b]].round(3), "pos j", P[iu[1][b]].round(3))
        first = False
    if sim.k % 10 == 0:
        pass
# print fallback statuses of first slack uses
