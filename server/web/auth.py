"""Who is signed in to the web pages: the session cookie, the token's role now, and the CSRF check on POSTs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Form, HTTPException, Request
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from server.context import ServerContext
from server.db.models import ApiToken
from server.web.session import COOKIE, SessionCodec, WebSession, csrf_ok, read_cookie, web_role


class PageError(HTTPException):
    """An error of a web page, answered with an HTML page (the JSON API keeps its JSON errors)."""


class SignInRequired(Exception):
    """The page needs a signed-in user; the handler sends the browser to the sign-in page."""

    def __init__(self, next_url: str) -> None:
        super().__init__(next_url)
        self.next_url = next_url


@dataclass(frozen=True)
class WebUser:
    """A signed-in person: the token's name, web role (viewer or operator) and the session's CSRF value."""

    name: str
    role: str
    csrf: str
    token_sha256: str

    @property
    def is_operator(self) -> bool:
        """Whether this user may acknowledge alerts, promote references and requeue epochs."""
        return self.role == "operator"


def token_by_secret(ctx: ServerContext, token_sha256: str) -> tuple[str, str] | None:
    """(name, API role) of the valid, unrevoked token with this hash, or None."""
    with ctx.sessions() as session:
        row = session.scalar(select(ApiToken).where(ApiToken.token_sha256 == token_sha256))
        if row is None or row.revoked_at is not None:
            return None
        return row.name, row.role


def codec(request: Request) -> SessionCodec:
    """The app's session codec."""
    c: SessionCodec = request.app.state.web_codec
    return c


def session_of(request: Request) -> WebSession | None:
    """The verified session of the request's cookie, if any."""
    return codec(request).verify(read_cookie(request.headers.get("cookie"), COOKIE))


async def optional_user(request: Request) -> WebUser | None:
    """The signed-in user, or None (no cookie, bad cookie, expired, or the token was revoked)."""
    s = session_of(request)
    if s is None:
        return None
    role = web_role(await request.app.state.tokens.role_by_hash(request.app.state.ctx, s.token_sha256))
    if role is None:
        return None
    return WebUser(s.name, role, s.csrf, s.token_sha256)


async def require_viewer(request: Request) -> WebUser:
    """Any signed-in user; anyone else is sent to the sign-in page."""
    user = await optional_user(request)
    if user is None:
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        raise SignInRequired(target)
    return user


async def require_operator(user: Annotated[WebUser, Depends(require_viewer)]) -> WebUser:
    """A signed-in operator (an admin token)."""
    if not user.is_operator:
        raise PageError(403, "this needs an operator sign-in (an admin token)")
    return user


async def check_csrf(request: Request, user: Annotated[WebUser, Depends(require_viewer)],
                     csrf: Annotated[str | None, Form()] = None) -> WebUser:
    """Refuse a POST whose CSRF value (form field `csrf` or header X-CSRF-Token) is not the session's."""
    given = csrf or request.headers.get("x-csrf-token")
    if not csrf_ok(user.csrf, given):
        raise PageError(403, "missing or wrong CSRF token: reload the page and try again")
    return user


async def operator_post(user: Annotated[WebUser, Depends(check_csrf)]) -> WebUser:
    """A POST by a signed-in operator with a valid CSRF value."""
    if not user.is_operator:
        raise PageError(403, "this needs an operator sign-in (an admin token)")
    return user


async def lookup_token(ctx: ServerContext, token_sha256: str) -> tuple[str, str] | None:
    """token_by_secret in a worker thread."""
    return await run_in_threadpool(token_by_secret, ctx, token_sha256)


ViewerDep = Annotated[WebUser, Depends(require_viewer)]
OperatorDep = Annotated[WebUser, Depends(require_operator)]
PostDep = Annotated[WebUser, Depends(check_csrf)]
OperatorPostDep = Annotated[WebUser, Depends(operator_post)]
