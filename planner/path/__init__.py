"""Path planning: from a mission to a collision-free virtual tube.

``planning`` (the one entry point, :func:`plan_mission`), ``cost`` (length plus obstacle
penalty), ``search`` (the search box, initial flock and polish every population planner
shares), ``pio`` and ``rivals`` (PIO; PSO, GA and PPPIO), ``exact`` (the shortest path at
a clearance, the reference and the route check) and ``tube_fit`` (waypoints to a tube).
"""
