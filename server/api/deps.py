"""Request dependencies: the server context, a database session and token authentication."""

from __future__ import annotations

import asyncio
import math
import re
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BeforeValidator
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server.context import ServerContext
from server.tokens import hash_token, lookup_hash

bearer = HTTPBearer(auto_error=False, description="read token (hazard managers) or admin token (operations)")
TOKEN_CACHE_S = 5.0


async def get_ctx(request: Request) -> ServerContext:
    """The server context the app was built with."""
    ctx: ServerContext = request.app.state.ctx
    return ctx


def get_session(ctx: Annotated[ServerContext, Depends(get_ctx)]) -> Iterator[Session]:
    """A read session for one request."""
    with ctx.sessions() as session:
        yield session


class TokenCache:
    """Roles of recently seen tokens, by hash, for a few seconds (revocation takes effect within that).

    An entry past half its life is re-read from the database in the background by the next request that
    uses it, so a token in steady use never expires and its callers never all wait on the database at once.
    """

    def __init__(self) -> None:
        self._entries: dict[str, tuple[float, str | None, bool]] = {}  # seen at, role, ever issued
        self._refreshing: dict[str, asyncio.Task[str | None]] = {}

    def cached_role(self, key: str, ctx: ServerContext | None = None) -> str | None:
        """The role of a token hash seen within the cache time, without waiting on the database."""
        hit = self._entries.get(key)
        if hit is None:
            return None
        age = time.monotonic() - hit[0]
        if age >= TOKEN_CACHE_S:
            return None
        if ctx is not None and age >= TOKEN_CACHE_S / 2 and key not in self._refreshing:
            self._refreshing[key] = asyncio.ensure_future(self._load(ctx, key))
        return hit[1]

    async def _load(self, ctx: ServerContext, key: str) -> str | None:
        try:
            now = time.monotonic()
            role, issued = await run_in_threadpool(lookup_hash, ctx, key)
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[key] = (now, role, issued)
            return role
        finally:
            self._refreshing.pop(key, None)

    def issued(self, key: str) -> bool:
        """Whether the token hash, last looked up, belonged to a token ever issued (revoked or expired now)."""
        hit = self._entries.get(key)
        return hit is not None and hit[2]

    async def role(self, ctx: ServerContext, token: str) -> str | None:
        """The token's role, from the cache or (in a worker thread) the database."""
        return await self.role_by_hash(ctx, hash_token(token))

    async def role_by_hash(self, ctx: ServerContext, key: str) -> str | None:
        """The role of a token hash (web sessions carry the hash, not the secret)."""
        hit = self._entries.get(key)
        if hit is not None and time.monotonic() - hit[0] < TOKEN_CACHE_S:
            return hit[1]
        pending = self._refreshing.get(key)
        if pending is not None:
            return await asyncio.shield(pending)
        task = asyncio.ensure_future(self._load(ctx, key))
        self._refreshing[key] = task
        return await asyncio.shield(task)


class FailureLimiter:
    """Wrong tokens per client: the first `free` cost nothing, then each one blocks the client for a delay that
    doubles (base_s, 2 base_s, ... up to max_s); a blocked client gets 429 without its token being looked at.

    A token already known valid (in the TokenCache) still works from a blocked address, so a guesser behind
    the same NAT as a hazard manager does not lock them out. Counts are forgotten after forget_s without a
    failure; at most max_clients addresses are tracked (the oldest are dropped).
    """

    def __init__(self, free: int = 5, base_s: float = 1.0, max_s: float = 300.0, forget_s: float = 900.0,
                 max_clients: int = 10_000, clock: Callable[[], float] = time.monotonic) -> None:
        self.free, self.base_s, self.max_s, self.forget_s = free, base_s, max_s, forget_s
        self.max_clients = max_clients
        self.clock = clock
        self._clients: dict[str, tuple[int, float, float]] = {}  # failures, last failure, blocked until

    def retry_after(self, client: str) -> float:
        """Seconds this client must wait before its next token is checked (0 when it may go on)."""
        entry = self._clients.get(client)
        if entry is None:
            return 0.0
        now = self.clock()
        if now - entry[1] > self.forget_s:
            del self._clients[client]
            return 0.0
        return max(0.0, entry[2] - now)

    def failed(self, client: str) -> float:
        """Record a wrong token; returns the delay it imposes (0 while within the free failures)."""
        now = self.clock()
        count, last, _ = self._clients.pop(client, (0, now, now))
        if now - last > self.forget_s:
            count = 0
        count += 1
        delay = 0.0 if count <= self.free else min(self.max_s, self.base_s * 2 ** (count - self.free - 1))
        self._clients[client] = (count, now, now + delay)
        while len(self._clients) > self.max_clients:
            del self._clients[next(iter(self._clients))]
        return delay


def _client(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


def _too_many(wait_s: float) -> HTTPException:
    seconds = max(1, math.ceil(wait_s))
    return HTTPException(429, f"too many wrong tokens from this address: try again in {seconds} s",
                         headers={"Retry-After": str(seconds)})


async def _role(request: Request, credentials: HTTPAuthorizationCredentials | None) -> str:
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
        raise HTTPException(401, "missing token: send 'Authorization: Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})
    tokens: TokenCache = request.app.state.tokens
    limiter: FailureLimiter = request.app.state.auth_failures
    client = _client(request)
    wait_s = limiter.retry_after(client)
    if wait_s > 0 and tokens.cached_role(hash_token(credentials.credentials)) is None:
        raise _too_many(wait_s)
    role = await tokens.role(request.app.state.ctx, credentials.credentials)
    if role is None:
        if tokens.issued(hash_token(credentials.credentials)):  # revoked or expired: not a guess
            raise HTTPException(401, "unknown, expired or revoked token", headers={"WWW-Authenticate": "Bearer"})
        delay = limiter.failed(client)
        if delay > 0:
            raise _too_many(delay)
        raise HTTPException(401, "unknown, expired or revoked token", headers={"WWW-Authenticate": "Bearer"})
    return str(role)  # a valid token does not clear the count: a read token must not reset admin guesses


async def require_read(request: Request,
                       credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> str:
    """Any valid token."""
    return await _role(request, credentials)


async def require_admin(request: Request,
                        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> str:
    """An admin token."""
    role = await _role(request, credentials)
    if role != "admin":
        raise HTTPException(403, "this needs an admin token")
    return role


_ISO_TIME = re.compile(r"^\d{4}-\d{2}-\d{2}([T ]\d{2}:\d{2}(:\d{2}(\.\d{1,9})?)?)?(Z|[+-]\d{2}:?\d{2})?$")


def _iso_time_only(value: object) -> object:
    """Refuse a number where a time belongs (pydantic would read ?until=0.5 as 1970-01-01T00:00:00.5Z)."""
    if isinstance(value, str) and not _ISO_TIME.match(value):
        raise ValueError(f"{value[:40]!r} is not an ISO 8601 time; give e.g. 2026-05-01T00:00:00Z")
    return value


TimeQuery = Annotated[datetime | None, BeforeValidator(_iso_time_only)]
"""A since/until query parameter: ISO 8601 only (numbers are refused, not taken as Unix time)."""

SAFE_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
IdPath = Annotated[str, Path(pattern=SAFE_NAME, max_length=64, description="station or virtual point id")]
PRODUCT_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*(/[A-Za-z0-9][A-Za-z0-9._-]*)*$"
ProductName = Annotated[str, Path(pattern=PRODUCT_NAME, max_length=128,
                                  description="product name, e.g. change/displacement.png")]
SessionDep = Annotated[Session, Depends(get_session)]
CtxDep = Annotated[ServerContext, Depends(get_ctx)]
ReadDep = Annotated[str, Depends(require_read)]
AdminDep = Annotated[str, Depends(require_admin)]
