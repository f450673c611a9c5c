"""Request dependencies: the server context, a database session and token authentication."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server.context import ServerContext
from server.tokens import hash_token, role_of_hash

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
        self._entries: dict[str, tuple[float, str | None]] = {}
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
            role = await run_in_threadpool(role_of_hash, ctx, key)
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[key] = (now, role)
            return role
        finally:
            self._refreshing.pop(key, None)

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


async def _role(request: Request, credentials: HTTPAuthorizationCredentials | None) -> str:
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
        raise HTTPException(401, "missing token: send 'Authorization: Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})
    role = await request.app.state.tokens.role(request.app.state.ctx, credentials.credentials)
    if role is None:
        raise HTTPException(401, "unknown or revoked token", headers={"WWW-Authenticate": "Bearer"})
    return str(role)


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


SAFE_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
IdPath = Annotated[str, Path(pattern=SAFE_NAME, max_length=64, description="station or virtual point id")]
PRODUCT_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*(/[A-Za-z0-9][A-Za-z0-9._-]*)*$"
ProductName = Annotated[str, Path(pattern=PRODUCT_NAME, max_length=128,
                                  description="product name, e.g. change/displacement.png")]
SessionDep = Annotated[Session, Depends(get_session)]
CtxDep = Annotated[ServerContext, Depends(get_ctx)]
ReadDep = Annotated[str, Depends(require_read)]
AdminDep = Annotated[str, Depends(require_admin)]
