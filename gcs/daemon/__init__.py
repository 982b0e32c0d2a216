"""The ground-station daemon: pure parts first, the Zenoh and MAVLink edges on top.

``service`` (the daemon's Zenoh edge), ``monitor`` (the independent safety monitor on the
vehicles' telemetry), ``config`` (layered configuration), ``store`` (SQLite), ``tlog``
and ``flight_log`` (the recorded MAVLink streams, and reading them back).
"""
