import sys, numpy as np, matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from swarm_runtime.config.scenario import resolve
from tools.simulate import SwarmSimulation
from tube_service.runner import tube_from_msg
s = resolve(sys.argv[1], ["run.noise=false"] + sys.argv[3:])
times = [float(x) for x in sys.argv[2].split(",")]
sim = SwarmSimulation(s)
fig, axes = plt.subplots(len(times), 1, figsize=(14, 3.2 * len(times)))
hulls = {}
orig = sim.tube.step
def wrapped(*a, **k):
    out = orig(*a, **k); hulls.clear(); hulls.update(out.hulls); return out
sim.tube.step = wrapped
ti = 0
while not sim.done and ti < len(times):
    t = sim.snapshot.t
    rec = sim.step()
    if abs(t - times[ti]) < 1e-6:
        ax = axes[ti] if len(times) > 1 else axes
        tube = sim.current_tube
        poly = tube.polygon(effective=True)
        x, y = poly.exterior.xy; ax.plot(x, y, "b--", lw=0.8)
        x, y = tube.polygon(effective=False).exterior.xy; ax.plot(x, y, "k-", lw=0.8)
        for i, hm in hulls.items():
            v = np.array(hm.vertices)
            if len(v): ax.fill(v[:, 0], v[:, 1], alpha=0.08, color="g")
        for i, xx in rec.truth.items():
            ax.add_patch(plt.Circle(xx[:2], 0.2, fill=False, color="r" if hulls[i].outside else "k"))
            ax.text(xx[0], xx[1], str(i), fontsize=7)
            ax.plot(*np.array(hulls[i].subgoal[:2]), "x", color="m", ms=4)
        for o in sim.world.obstacles:
            fp = o.footprint(t); x, y = fp.exterior.xy; ax.fill(x, y, color="r", alpha=0.5)
        ax.set_aspect("equal"); ax.set_xlim(-0.5, 20); ax.set_title(f"t={t:.1f}")
        ti += 1
plt.tight_layout(); plt.savefig("/tmp/snap.png", dpi=80)
