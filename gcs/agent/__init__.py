"""The per-vehicle agent: a separate process that shares only the protocol with the daemon.

``agent`` (one vehicle's agent: its flight phases and its step of the law), ``runner``
(several agents in one process: the Zenoh session, the control thread) and ``link``
(its MAVSDK edge: one vehicle's MAVLink connection).
"""
