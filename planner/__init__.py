"""Pure computation: missions, geometry, tube planning (PIO and rivals), the tube,
the swarm velocity law and the offline simulation.  No sockets, clocks or printing."""
