"""Request dependencies: the server context, a database session and token authentication."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server.context import ServerContext
from server.tokens import hash_token, role_of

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
    """Roles of recently seen tokens, by hash, for a few seconds (revocation takes effect within that)."""

    def __init__(self) -> None:
        self._entries: dict[str, tuple[float, str | None]] = {}

    def cached_role(self, key: str) -> str | None:
        """The role of a token hash seen within the cache time, without touching the database."""
        hit = self._entries.get(key)
        if hit is None or time.monotonic() - hit[0] >= TOKEN_CACHE_S:
            return None
        return hit[1]

    async def role(self, ctx: ServerContext, token: str) -> str | None:
        """The token's role, from the cache or (in a worker thread) the database."""
        key = hash_token(token)
        hit = self._entries.get(key)
        now = time.monotonic()
        if hit is not None and now - hit[0] < TOKEN_CACHE_S:
            return hit[1]
        role = await run_in_threadpool(role_of, ctx, token)
        if len(self._entries) > 10_000:
            self._entries.clear()
        self._entries[key] = (now, role)
        return role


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
