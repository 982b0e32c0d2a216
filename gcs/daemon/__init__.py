"""The ground-station daemon: pure parts first, the Zenoh and MAVLink edges on top.

Pure: ``compile`` (mission text -> the swarm plan message), ``phases`` (the phase table),
``presence`` (liveliness, state and telemetry stamps -> lost), ``verdict`` (failures,
the time limit, completed or failed), ``status`` (the status reply).  Edges: ``service``
(the daemon's Zenoh edge wiring them), ``monitor`` (the independent safety monitor on
the vehicles' telemetry), ``store`` (SQLite), ``tlog`` and ``flight_log`` (the recorded
MAVLink streams, and reading them back); ``config`` (layered configuration).
"""
