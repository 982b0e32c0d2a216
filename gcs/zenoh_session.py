"""Opening Zenoh sessions: the daemon's own router, or a client of existing routers.

One place builds every Zenoh configuration Columba uses:

* ``router`` (the daemon's default): the session *is* a router listening on
  ``listen`` (default ``tcp/127.0.0.1:7447``) with multicast scouting off, so nothing
  else has to be started.
* ``client``: connects to routers at ``connect`` endpoints (how agents reach the daemon,
  and how a deployment across machines reaches a stock ``zenohd``).
* ``peer``: for tests and special set-ups.

A Zenoh JSON5 file (``config_file``) is loaded first; the explicit keys then override it.

Security (:mod:`columba.gcs.security`): ``auth`` is a client's user name and password
(Zenoh ``usrpwd``); a router's ``router_auth`` holds its dictionary and
``access_control`` its rules.  :meth:`ZenohSettings.with_credentials` fills them in.
"""

from __future__ import annotations

import dataclasses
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
    auth: tuple[str, str] | None = field(default=None, repr=False)  # (user, password) of this session
    router_auth: dict | None = field(default=None, repr=False)  # a router's transport/auth/usrpwd
    access_control: dict | None = field(default=None, repr=False)

    def with_auth(self, user: str, password: str) -> "ZenohSettings":
        return dataclasses.replace(self, auth=(user, password))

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
    if settings.router_auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(settings.router_auth))
    elif settings.auth is not None:
        user, password = settings.auth
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if settings.access_control is not None:
        conf.insert_json5("access_control", json.dumps(settings.access_control))
    return conf


def open_session(settings: ZenohSettings):  # -> zenoh.Session
    """Open a Zenoh session; raises ``zenoh.ZError`` if a client cannot reach a router."""
    import zenoh

    return zenoh.open(build_config(settings))
