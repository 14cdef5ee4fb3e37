"""UAV agents: the double-integrator model, the distributed MPC planner and the agent process."""
