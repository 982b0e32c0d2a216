"""The Columba service: the GCS daemon, the per-vehicle agents, what they share, and the CLI.

``daemon`` and ``agent`` are separate processes that share ``protocol`` (Zenoh keys and
messages), ``clock`` and ``zenoh_session``; ``mavlink`` is the wire format the monitor and
the simulator both speak; ``harness`` runs the whole stack on loopback for ``demo``, the
tests and the benchmarks; ``cli`` and ``commands`` are the ``columba`` command.
"""
