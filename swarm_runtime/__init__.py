"""The base of tube-swarm: messages, keys, configuration, bus, clock, faults and the world.

Nothing here imports the agents or the tube service: arrows point down, from tools to agents and
tube_service, and from both to swarm_runtime.
"""

__version__ = "0.1.0"
