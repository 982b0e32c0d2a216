"""Who may say what on Columba's Zenoh network: credentials, access control, signatures.

Secure by default.  On its first start the GCS daemon generates, in its data directory
(``<data_dir>/security/``, files readable by the owner only):

``credentials.json``  every identity's Zenoh user name and password, and the GCS's
                      public signing key: what a bench on one machine hands to the
                      agents (``columba agent run --credentials FILE``) and to the CLI
                      (``columba mission --credentials FILE``)
``users.txt``         the router's user:password dictionary (Zenoh ``usrpwd`` auth)
``gcs_signing.pem``   the GCS's Ed25519 private key
``router.json5``      a Zenoh router configuration (auth + access control), for a
                      deployment whose router is a separate process (``zenohd``)

``columba gcs credentials --agent 5 --out agent-5.json`` writes the file for one vehicle's
companion computer (its own identity only); ``--operator`` the CLI's.

Identities and what Zenoh's access control (default deny) lets each one do, under the
key prefix (``columba``):

* ``gcs`` (the daemon): publish plans, swarm commands and the fleet report, declare the
  GCS queryables and answer them, its liveliness token.  When the daemon hosts the
  router it *is* the router; the identity is used when it joins an external one.
* ``agent-<vid>`` (one per vehicle id, :mod:`columba.planner.mission.ids`; 1-254 by default,
  ``[security] agents`` more for a mission of several MAVLink networks): publish its own state keys (in
  any grid cell, ``state/*/<vid>`` and the copies ``state/*/moved/<vid>``) and its
  own liveliness token, query the current plan and swarm command, subscribe.
* ``operator`` (the CLI): query ``mission/upload``, ``mission/status``,
  ``mission/command``, the current plan and swarm command, subscribe.

Everything may be received by every authenticated identity (nothing here is secret but
the credentials).  An outsider without credentials cannot open a session at all.

Defence in depth: whatever the router lets through, an agent obeys a plan, a swarm
command or a fleet report only if it carries the GCS's Ed25519 signature over its key
and payload (the Zenoh attachment), and uses a state only once
:mod:`columba.planner.swarm.admission` admits it.

Turning security off (``columba gcs serve --insecure``, ``[security] enabled = false``,
``--insecure`` for agents and the CLI) is a lab-bench shortcut, logged as a warning by
every process that takes it: no Zenoh authentication or access control.  States are
still validated, and the GCS still signs what it says: an agent or CLI that has the
credentials file (given, or found at the default path) still checks the signature, so a
stranger on the bench cannot command the swarm; one without accepts unsigned messages
(logged).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import logging
import os
import secrets
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from columba.planner.mission.ids import MAX_VID, NETWORK_SIZE

log = logging.getLogger(__name__)

# agent identities are by vehicle id (planner/mission/ids.py), not by one network's sysid:
# DEFAULT_AGENTS (one MAVLink network's 254) are generated unless more are asked for
MAX_AGENT_SYSID = MAX_VID
DEFAULT_AGENTS = NETWORK_SIZE
GCS_USER = "gcs"
OPERATOR_USER = "operator"
CREDENTIALS_FILE = "credentials.json"
DICTIONARY_FILE = "users.txt"
SIGNING_KEY_FILE = "gcs_signing.pem"
ROUTER_CONFIG_FILE = "router.json5"
CREDENTIALS_ENV = "COLUMBA_CREDENTIALS"
FORMAT = 1
SIGNATURE_SIZE = 64  # Ed25519
_DOMAIN = b"columba-gcs-v1\0"  # signatures are over this, the key expression, NUL, the payload

INSECURE_WARNING = ("security is OFF (a lab-bench shortcut): no Zenoh authentication, no access control; "
                    "anyone on the network can join")


class SecurityError(ValueError):
    """Credentials missing, unreadable or of the wrong kind; the message says which file."""


def agent_user(sysid: int) -> str:
    return f"agent-{int(sysid)}"


def security_dir(data_dir: str | Path) -> Path:
    return Path(data_dir) / "security"


# ----------------------------------------------------------------------- credentials
@dataclass(frozen=True)
class Credentials:
    """Zenoh identities (user -> password) and the GCS's public signing key (raw, 32 bytes)."""

    users: dict[str, str]
    gcs_public_key: bytes
    source: str = "<credentials>"

    def password(self, user: str) -> str:
        try:
            return self.users[user]
        except KeyError:
            raise SecurityError(f"{self.source}: no credentials for {user!r} "
                                f"(it holds {', '.join(sorted(self.users)) or 'none'})") from None

    def subset(self, users: Iterable[str]) -> "Credentials":
        return Credentials({u: self.password(u) for u in users}, self.gcs_public_key, self.source)

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, "gcs_public_key": self.gcs_public_key.hex(),
                           "users": self.users}, indent=1, sort_keys=True)

    @classmethod
    def load(cls, path: str | Path) -> "Credentials":
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except OSError as err:
            raise SecurityError(f"{path}: cannot read credentials: {err.strerror}") from None
        except ValueError as err:
            raise SecurityError(f"{path}: not a credentials file (not JSON: {err})") from None
        try:
            if data.get("format") != FORMAT:
                raise ValueError(f"format {data.get('format')!r}, expected {FORMAT}")
            key = bytes.fromhex(data["gcs_public_key"])
            if len(key) != 32:
                raise ValueError("gcs_public_key must be 32 bytes")
            users = {str(u): str(p) for u, p in dict(data["users"]).items()}
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise SecurityError(f"{path}: not a credentials file ({err})") from None
        return cls(users, key, str(path))


def default_credentials_path() -> Path | None:
    """``$COLUMBA_CREDENTIALS``, else the default data directory's file if it exists."""
    env = os.environ.get(CREDENTIALS_ENV)
    if env:
        return Path(env)
    p = security_dir("columba-data") / CREDENTIALS_FILE
    return p if p.is_file() else None


def resolve_credentials(path: str | Path | None, *, insecure: bool, who: str) -> Credentials | None:
    """The credentials a client process uses; raises :class:`SecurityError` with what to
    do when none are found.  ``insecure``: none needed (logged); any found are still used
    to check the GCS's signatures."""
    path = Path(path) if path is not None else default_credentials_path()
    if insecure:
        log.warning("%s: %s%s", who, INSECURE_WARNING,
                    "; no credentials file either: GCS messages are taken unsigned" if path is None else "")
        return None if path is None else Credentials.load(path)
    if path is None:
        raise SecurityError(
            f"{who}: no credentials: give --credentials FILE (the daemon writes "
            f"<data_dir>/security/{CREDENTIALS_FILE} on its first start; set ${CREDENTIALS_ENV}), "
            "or --insecure for a lab bench")
    return Credentials.load(path)


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    with open(directory / ".lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def write_private(path: Path, data: bytes | str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


@dataclass(frozen=True)
class SecurityFiles:
    """The data directory's security files (see the module docstring)."""

    directory: Path
    credentials: Credentials
    signing_key_pem: bytes = field(repr=False)

    @property
    def credentials_path(self) -> Path:
        return self.directory / CREDENTIALS_FILE

    @property
    def dictionary_path(self) -> Path:
        return self.directory / DICTIONARY_FILE

    @property
    def router_config_path(self) -> Path:
        return self.directory / ROUTER_CONFIG_FILE

    def signer(self) -> "Signer":
        return Signer.from_pem(self.signing_key_pem)


def ensure_security_files(directory: str | Path, prefix: str = "columba",
                          agents: int = DEFAULT_AGENTS) -> SecurityFiles:
    """Load the security files in ``directory``, generating whatever is missing (every
    identity's password, the signing key; atomically, under a lock, so two processes
    starting at once agree).  ``router.json5`` is rewritten for ``prefix``.  ``agents``: the
    identities ``agent-1`` .. ``agent-<agents>`` exist afterwards (vehicle ids; others kept)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    directory = Path(directory)
    with _locked(directory):
        key_path = directory / SIGNING_KEY_FILE
        if key_path.is_file():
            pem = key_path.read_bytes()
            try:
                private = serialization.load_pem_private_key(pem, password=None)
            except ValueError as err:
                raise SecurityError(f"{key_path}: not a private key: {err}") from None
            if not isinstance(private, Ed25519PrivateKey):
                raise SecurityError(f"{key_path}: not an Ed25519 private key")
        else:
            private = Ed25519PrivateKey.generate()
            pem = private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                        serialization.NoEncryption())
            write_private(key_path, pem)
            log.info("security: generated the GCS signing key %s", key_path)
        public = private.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        cred_path = directory / CREDENTIALS_FILE
        users: dict[str, str] = {}
        existing = Credentials.load(cred_path) if cred_path.is_file() else None
        if existing is not None:
            users = dict(existing.users)
            if existing.gcs_public_key != public:
                log.warning("security: %s held another signing key; rewritten with %s's", cred_path, key_path)
        wanted = [GCS_USER, OPERATOR_USER, *(agent_user(i) for i in range(1, min(int(agents), MAX_AGENT_SYSID) + 1))]
        missing = [u for u in wanted if u not in users]
        for user in missing:
            users[user] = secrets.token_urlsafe(24)  # [A-Za-z0-9_-]: no ':' for the dictionary
        creds = Credentials(users, public, str(cred_path))
        if missing or existing is None or existing.gcs_public_key != public:
            write_private(cred_path, creds.to_json())
            log.info("security: generated Zenoh credentials for %d identities in %s", len(missing), cred_path)
        dictionary = "".join(f"{u}:{p}\n" for u, p in sorted(users.items()))
        dict_path = directory / DICTIONARY_FILE
        if not dict_path.is_file() or dict_path.read_text() != dictionary:
            write_private(dict_path, dictionary)
        files = SecurityFiles(directory, creds, pem)
        write_private(files.router_config_path, json.dumps(router_config(files, prefix, []), indent=1))
        return files


# ----------------------------------------------------------------------- access control
_ALL_MESSAGES = ["put", "delete", "query", "reply", "declare_queryable", "declare_subscriber",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def access_control(prefix: str, users: Iterable[str], upstream: Iterable[str] = ()) -> dict[str, Any]:
    """Zenoh's ``access_control`` block (default deny) for the identities in ``users``.

    ``upstream``: the Zenoh ids of the routers this one connects to (a router mesh).  A
    router that connects out authenticates itself (as ``gcs``, :func:`router_auth`), but
    Zenoh's user/password check is one-way: the router it reached is known to it only
    by its id, so that id is granted what ``gcs`` may do (it forwards the others' words,
    already checked where they entered the mesh)."""
    p = prefix.rstrip("/")
    users = sorted(users)
    agents = sorted((u for u in users if u.startswith("agent-")), key=lambda u: int(u.split("-", 1)[1]))
    rules: list[dict[str, Any]] = [
        # anybody authenticated may subscribe and receive (nothing here is secret)
        {"id": "subscribe", "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": [f"{p}/**"]},
        {"id": "receive", "messages": list(_ALL_MESSAGES), "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{p}/**"]},
        {"id": "gcs", "messages": ["put", "delete", "query", "reply", "declare_queryable", "liveliness_token"],
         "flows": ["ingress"], "permission": "allow", "key_exprs": [f"{p}/**"]},
        {"id": "agent-queries", "messages": ["query"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/plan/current", f"{p}/swarm/command"]},
        {"id": "operator-queries", "messages": ["query"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/mission/upload", f"{p}/mission/status", f"{p}/mission/command",
                       f"{p}/plan/current", f"{p}/swarm/command"]},
    ]
    subjects: list[dict[str, Any]] = [
        {"id": "everyone", "usernames": users},
        {"id": "gcs", "usernames": [GCS_USER]},
        {"id": "operator", "usernames": [OPERATOR_USER]},
    ]
    policies: list[dict[str, Any]] = [
        {"rules": ["subscribe", "receive"], "subjects": ["everyone"]},
        {"rules": ["gcs"], "subjects": ["gcs"]},
        {"rules": ["operator-queries"], "subjects": ["operator"]},
    ]
    upstream = sorted(upstream)
    if upstream:
        subjects.append({"id": "upstream-routers", "zids": upstream})
        policies.append({"rules": ["subscribe", "receive", "gcs"], "subjects": ["upstream-routers"]})
    if agents:
        subjects.append({"id": "agents", "usernames": agents})
        policies.append({"rules": ["agent-queries"], "subjects": ["agents"]})
    for user in agents:
        sysid = user.split("-", 1)[1]
        rules.append({"id": f"own-{sysid}", "messages": ["put", "liveliness_token"], "flows": ["ingress"],
                      "permission": "allow",
                      "key_exprs": [f"{p}/state/*/{sysid}", f"{p}/state/*/moved/{sysid}", f"{p}/alive/agent/{sysid}"]})
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"rules": [f"own-{sysid}"], "subjects": [user]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_auth(files: SecurityFiles) -> dict[str, Any]:
    """``transport/auth/usrpwd`` of a router: its own identity and the dictionary."""
    return {"user": GCS_USER, "password": files.credentials.password(GCS_USER),
            "dictionary_file": str(files.dictionary_path.resolve())}


def secured_router(settings: Any, files: SecurityFiles, prefix: str = "columba", upstream: Iterable[str] = ()) -> Any:
    """A router's :class:`~columba.gcs.zenoh_session.ZenohSettings` that requires
    Columba's credentials and applies its access control (``upstream``: the ids of the
    routers it connects to, :func:`access_control`)."""
    return dataclasses.replace(settings, router_auth=router_auth(files),
                               access_control=access_control(prefix, files.credentials.users, upstream))


def router_config(files: SecurityFiles, prefix: str, listen: list[str], *, connect: Iterable[str] = (),
                  upstream: Iterable[str] = (), zid: str | None = None) -> dict[str, Any]:
    """A whole Zenoh router configuration with Columba's auth and access control; for a
    router of a mesh, the routers it connects to (``connect`` endpoints, ``upstream`` their
    Zenoh ids) and its own fixed id ``zid`` (for the routers that connect to it)."""
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": listen or ["tcp/127.0.0.1:7447"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": router_auth(files)}},
        "access_control": access_control(prefix, files.credentials.users, upstream),
    }
    if connect:
        conf["connect"] = {"endpoints": list(connect)}
    if zid is not None:
        conf["id"] = zid
    return conf


# ----------------------------------------------------------------------- signatures
def _message(key_expr: str, payload: bytes) -> bytes:
    return _DOMAIN + str(key_expr).encode() + b"\0" + payload


class Signer:
    """Signs what the GCS publishes (plans, swarm commands, fleet reports, replies)."""

    def __init__(self, private_key: Any) -> None:
        self._key = private_key

    @classmethod
    def from_pem(cls, pem: bytes) -> "Signer":
        from cryptography.hazmat.primitives import serialization

        return cls(serialization.load_pem_private_key(pem, password=None))

    def sign(self, key_expr: str, payload: bytes | str) -> bytes:
        data = payload.encode() if isinstance(payload, str) else payload
        return self._key.sign(_message(key_expr, data))


class Verifier:
    """Checks the GCS's signature (the Zenoh attachment) on a sample or reply."""

    def __init__(self, public_key: bytes) -> None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        self._key = Ed25519PublicKey.from_public_bytes(public_key)

    def valid(self, key_expr: str, payload: bytes, attachment: bytes | None) -> bool:
        from cryptography.exceptions import InvalidSignature

        if attachment is None or len(attachment) != SIGNATURE_SIZE:
            return False
        try:
            self._key.verify(attachment, _message(key_expr, payload))
        except InvalidSignature:
            return False
        return True

    def check_sample(self, sample: Any) -> bool:
        """A Zenoh sample (publication or a reply's ``ok``) signed by the GCS?"""
        att = sample.attachment
        return self.valid(str(sample.key_expr), sample.payload.to_bytes(),
                          None if att is None else att.to_bytes())
