"""Opening Zenoh sessions: the daemon's own router, or a client of existing routers.

One place builds every Zenoh configuration Columba uses:

* ``router`` (the daemon's default): the session *is* a router listening on
  ``listen`` (default ``tcp/127.0.0.1:7447``) with multicast scouting off, so nothing
  else has to be started.
* ``client``: connects to routers at ``connect`` endpoints (how agents reach the daemon,
  and how a deployment across machines reaches a stock ``zenohd``).
* ``peer``: for tests and special set-ups.

A Zenoh JSON5 file (``config_file``) is loaded first; the explicit keys then override it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class ZenohSettings:
    mode: Literal["router", "client", "peer"] = "router"
    listen: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    connect: list[str] = field(default_factory=list)
    config_file: Path | None = None
    multicast_scouting: bool = False

    @classmethod
    def client_of(cls, endpoints: list[str] | str = DEFAULT_ENDPOINT) -> "ZenohSettings":
        eps = [endpoints] if isinstance(endpoints, str) else list(endpoints)
        return cls(mode="client", listen=[], connect=eps)


def build_config(settings: ZenohSettings):  # -> zenoh.Config
    import zenoh

    conf = zenoh.Config.from_file(str(settings.config_file)) if settings.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    if settings.listen or settings.mode == "router":
        conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    if settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    return conf


def open_session(settings: ZenohSettings):  # -> zenoh.Session
    """Open a Zenoh session; raises ``zenoh.ZError`` if a client cannot reach a router."""
    import zenoh

    return zenoh.open(build_config(settings))
