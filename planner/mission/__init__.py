"""Missions: the validated description of one swarm passage and its world.

``schema`` (the mission's pydantic models and :class:`MissionError`), ``loading`` (a file:
schema, then feasibility), ``feasibility`` (start, goal, route and given tube checked
against the obstacles), ``geometry`` (obstacle distances and segment clearance) and
``frames`` (the mission plane against MAVLink's local NED).
"""
