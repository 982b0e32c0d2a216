"""Who may press the web view's controls: the operator (:class:`OperatorAuth`).

Viewing needs nothing.  Upload, start, hold, land and abort need, in the request's
``Authorization: Bearer <token>`` header (or ``X-Columba-Token``), either the random
token the daemon prints at start or the operator's Zenoh password from the daemon's
credentials (:mod:`columba.gcs.security`, identity ``operator``).  A header, not a
cookie: another site's page cannot make the operator's browser send it (no CSRF).
Compared in constant time.
"""

from __future__ import annotations

import hmac
import secrets
from collections.abc import Mapping
from dataclasses import dataclass

MISSING = ("operator token required: give the token `columba gcs serve` printed at start "
           "(or the operator password of its credentials.json)")
WRONG = "wrong operator token: nothing was done"


def new_token() -> str:
    """A fresh operator token (128 random bits, URL-safe)."""
    return secrets.token_urlsafe(16)


@dataclass(frozen=True)
class Refusal:
    """Why a control request is refused: the HTTP status (401 missing, 403 wrong) and the text."""

    status: int
    message: str


@dataclass(frozen=True)
class OperatorAuth:
    """The secrets a control request may carry; ``password``: the operator's (None: token only)."""

    token: str
    password: str | None = None

    def check(self, headers: Mapping[str, str]) -> Refusal | None:
        """None if ``headers`` carry a valid secret, else the :class:`Refusal`."""
        given = presented(headers)
        if not given:
            return Refusal(401, MISSING)
        ok = hmac.compare_digest(given.encode(), self.token.encode())
        if self.password:
            ok |= hmac.compare_digest(given.encode(), self.password.encode())
        return None if ok else Refusal(403, WRONG)


def presented(headers: Mapping[str, str]) -> str:
    """The secret a request presents ('' if none)."""
    auth = headers.get("Authorization", "")
    if auth[:7].lower() == "bearer ":
        return auth[7:].strip()
    return headers.get("X-Columba-Token", "").strip()
