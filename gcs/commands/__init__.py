"""One module per ``columba`` subcommand; each exposes a click object named ``command``.

Heavy imports (zenoh, mavsdk, matplotlib) stay inside the command bodies so that
``columba --help`` and the pure commands start fast.
"""
