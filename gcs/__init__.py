"""The Columba service: GCS daemon, per-vehicle agents, Zenoh protocol and the CLI."""
