"""What users run: the `swarm` CLI, the one-process simulation, replay, analysis and benchmarks."""
