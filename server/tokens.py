"""API tokens: random secrets shown once, stored as SHA-256 only."""

from __future__ import annotations

import hashlib
import secrets
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from server.context import ServerContext, now_utc
from server.db.models import ApiToken
from server.db.session import transaction
from shared.errors import SlopewatchError

ROLES = ("read", "admin")


def hash_token(token: str) -> str:
    """The stored form of a token."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def create_token(ctx: ServerContext, name: str, role: str, expires_at: datetime | None = None) -> str:
    """Create a token with a role, optionally expiring; returns the secret (it cannot be recovered later)."""
    if role not in ROLES:
        raise SlopewatchError(f"token role {role!r}: expected one of {ROLES}")
    if not name or len(name) > 64:
        raise SlopewatchError("token name: expected 1 to 64 characters")
    now = now_utc()
    if expires_at is not None and (expires_at.tzinfo is None or expires_at <= now):
        raise SlopewatchError(f"token expiry {expires_at.isoformat()}: expected an aware UTC time in the future")
    secret = f"sw{role[0]}_{secrets.token_urlsafe(32)}"
    try:
        with transaction(ctx.sessions) as session:
            session.add(ApiToken(name=name, role=role, token_sha256=hash_token(secret), created_at=now,
                                 expires_at=expires_at))
    except IntegrityError:
        raise SlopewatchError(f"a token named {name!r} exists already") from None
    return secret


def revoke_token(ctx: ServerContext, name: str) -> None:
    """Revoke a token by name."""
    with transaction(ctx.sessions) as session:
        row = session.scalar(select(ApiToken).where(ApiToken.name == name))
        if row is None:
            raise SlopewatchError(f"no token named {name!r}")
        row.revoked_at = now_utc()


def list_tokens(ctx: ServerContext) -> list[dict[str, str | None]]:
    """Names, roles and dates of every token (never the secrets)."""
    with ctx.sessions() as session:
        rows = session.scalars(select(ApiToken).order_by(ApiToken.id)).all()
        return [{"name": r.name, "role": r.role, "created_at": r.created_at.isoformat(),
                 "revoked_at": r.revoked_at.isoformat() if r.revoked_at else None,
                 "expires_at": r.expires_at.isoformat() if r.expires_at else None} for r in rows]


def role_of(ctx: ServerContext, token: str) -> str | None:
    """The role of a valid, unrevoked token, or None."""
    return role_of_hash(ctx, hash_token(token))


def role_of_hash(ctx: ServerContext, token_sha256: str, now: datetime | None = None) -> str | None:
    """The role of the valid (unrevoked, unexpired) token with this hash, or None."""
    return lookup_hash(ctx, token_sha256, now)[0]


def lookup_hash(ctx: ServerContext, token_sha256: str, now: datetime | None = None) -> tuple[str | None, bool]:
    """(role or None when revoked or expired, whether a token with this hash was ever issued)."""
    with ctx.sessions() as session:
        row = session.scalar(select(ApiToken).where(ApiToken.token_sha256 == token_sha256))
        if row is None:
            return None, False
        if row.revoked_at is not None:
            return None, True
        if row.expires_at is not None and row.expires_at <= (now or now_utc()):
            return None, True
        return row.role, True
