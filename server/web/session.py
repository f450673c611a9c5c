"""Web sign-in: a signed session cookie carrying the token's hash, and a CSRF secret per session.

The cookie is `<payload>.<signature>`: payload the URL-safe base64 of a small JSON document (token hash,
token name, CSRF secret, expiry), signature its HMAC-SHA256 under a key kept in the data dir. The token's
role is looked up again on every request (through the API's token cache), so revoking a token ends its
web sessions within seconds. Every POST must carry the session's CSRF secret (form field `csrf` or header
`X-CSRF-Token`); the sign-in form carries one tied to a short-lived pre-session cookie (double submit).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

from server.context import ServerContext
from shared.errors import SlopewatchError

COOKIE = "sw_session"
SIGNIN_COOKIE = "sw_signin"
WEB_ROLES = {"read": "viewer", "admin": "operator"}  # API token role -> web role


def web_role(token_role: str | None) -> str | None:
    """The web role of an API token role (read -> viewer, admin -> operator), None for no token."""
    return WEB_ROLES.get(token_role) if token_role is not None else None


@dataclass(frozen=True)
class WebSession:
    """A verified session cookie."""

    token_sha256: str
    name: str
    csrf: str
    expires_at: float


def key_path(ctx: ServerContext) -> Path:
    """Where the cookie signing key lives."""
    configured = ctx.config.web.session_key_file
    return Path(configured) if configured else ctx.paths.data_dir / "secrets" / "web_session.key"


def load_key(ctx: ServerContext) -> bytes:
    """The signing key, created (32 random bytes, mode 0600) on first use; shared by every server process."""
    path = key_path(ctx)
    try:
        key = path.read_bytes()
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:  # another process made it first
            key = path.read_bytes()
        else:
            with os.fdopen(fd, "wb") as f:
                f.write(secrets.token_bytes(32))
                f.flush()
                os.fsync(f.fileno())
            key = path.read_bytes()
    if len(key) < 32:
        raise SlopewatchError(f"{path}: the web session key must hold at least 32 bytes")
    return key


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


class SessionCodec:
    """Signs and verifies session cookies and sign-in CSRF values with one key."""

    def __init__(self, key: bytes, max_age_s: float) -> None:
        self._key = key
        self.max_age_s = max_age_s

    def _sign(self, payload: str) -> str:
        return _b64(hmac.new(self._key, payload.encode("ascii"), hashlib.sha256).digest())

    def issue(self, token_sha256: str, name: str, now: float | None = None) -> tuple[str, WebSession]:
        """A new cookie value and the session it stands for."""
        expires = (time.time() if now is None else now) + self.max_age_s
        session = WebSession(token_sha256, name, secrets.token_urlsafe(24), expires)
        doc = {"h": token_sha256, "n": name, "c": session.csrf, "e": int(expires)}
        payload = _b64(json.dumps(doc, separators=(",", ":")).encode())
        return f"{payload}.{self._sign(payload)}", session

    def verify(self, cookie: str | None, now: float | None = None) -> WebSession | None:
        """The session of a cookie value, or None when it is missing, forged, malformed or expired."""
        if not cookie or len(cookie) > 2048 or "." not in cookie:
            return None
        payload, _, signature = cookie.rpartition(".")
        if not hmac.compare_digest(self._sign(payload), signature):
            return None
        try:
            doc = json.loads(_unb64(payload))
            session = WebSession(str(doc["h"]), str(doc["n"]), str(doc["c"]), float(doc["e"]))
        except (ValueError, KeyError, TypeError):
            return None
        if session.expires_at < (time.time() if now is None else now):
            return None
        return session

    def signin_csrf(self, nonce: str) -> str:
        """The CSRF value the sign-in form must echo for a pre-session nonce."""
        return self._sign(f"signin:{nonce}")


def csrf_ok(expected: str, given: str | None) -> bool:
    """Whether a submitted CSRF value matches (constant time)."""
    return bool(given) and hmac.compare_digest(expected.encode(), (given or "").encode())


def cookie_header(name: str, value: str, *, max_age_s: float, secure: bool, path: str = "/") -> str:
    """A Set-Cookie value: HttpOnly, SameSite=Strict, scoped to the path."""
    parts = [f"{name}={value}", f"Path={path}", f"Max-Age={int(max_age_s)}", "HttpOnly", "SameSite=Strict"]
    if secure:
        parts.append("Secure")
    return "; ".join(parts)


def read_cookie(header: str | None, name: str) -> str | None:
    """One cookie's value from a Cookie header."""
    if not header:
        return None
    for part in header.split(";"):
        key, sep, value = part.strip().partition("=")
        if sep and key == name:
            return value
    return None
