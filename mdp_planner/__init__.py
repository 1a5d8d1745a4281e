"""mdp_planner: PRM + Dijkstra global planning, an MDP decision layer, TD3 local control."""

__version__ = '0.1.0'
