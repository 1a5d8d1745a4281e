"""``python -m mdp_planner.bringup``: the ``stack`` executable."""

from mdp_planner.bringup import main

main()
