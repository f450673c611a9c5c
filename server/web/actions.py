"""What a browser POSTs: sign in and out, acknowledge an alert, promote a reference, requeue an epoch.

Every POST carries the CSRF value (sign-in: the one tied to its pre-session cookie); the actions call the
same service functions as the CLI and the REST API.
"""

from __future__ import annotations

import secrets
from typing import Annotated
from urllib.parse import quote

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from server.alerts.acknowledge import acknowledge
from server.api.routes import epochs as api_epochs
from server.context import ServerContext
from server.reference import promote_reference
from server.tokens import hash_token
from server.web.auth import OperatorPostDep, PageError, PostDep, codec, lookup_token, optional_user
from server.web.render import CSRF_SLOT, render
from server.web.session import COOKIE, SIGNIN_COOKIE, cookie_header, csrf_ok, read_cookie, web_role
from shared.errors import SlopewatchError

router = APIRouter(include_in_schema=False)
SIGNIN_MAX_AGE_S = 1800


def _safe_next(target: str | None) -> str:
    """Only a path on this server (no scheme, no host, no //) is followed after sign-in."""
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/"
    return target


def signin_form(request: Request, next_url: str, error: str | None = None, status: int = 200) -> HTMLResponse:
    """The sign-in page with a fresh pre-session nonce (cookie) and its CSRF value (form)."""
    nonce = secrets.token_urlsafe(18)
    ctx: ServerContext = request.app.state.ctx
    csrf = codec(request).signin_csrf(nonce)
    html = render("signin.html", csrf=csrf, next_url=_safe_next(next_url), error=error, site_id=ctx.site.site_id,
                  title="Sign in", user=None, path="/signin")
    response = HTMLResponse(html.replace(CSRF_SLOT, csrf), status_code=status)
    response.headers.append("set-cookie", cookie_header(SIGNIN_COOKIE, nonce, max_age_s=SIGNIN_MAX_AGE_S,
                                                        secure=ctx.config.web.secure_cookie, path="/signin"))
    return response


@router.get("/signin", response_class=HTMLResponse)
async def signin_page(request: Request, next: str = "/") -> Response:
    """The sign-in form (a signed-in user goes straight on)."""
    if await optional_user(request) is not None:
        return RedirectResponse(_safe_next(next), status_code=303)
    return signin_form(request, next)


@router.post("/signin")
async def signin(request: Request, token: Annotated[str, Form(max_length=200)],
                 csrf: Annotated[str, Form(max_length=200)], next: Annotated[str, Form(max_length=2000)] = "/"
                 ) -> Response:
    """Exchange an API token for a session cookie (HttpOnly, SameSite=Strict); the token itself is not kept."""
    ctx: ServerContext = request.app.state.ctx
    nonce = read_cookie(request.headers.get("cookie"), SIGNIN_COOKIE)
    if not nonce or not csrf_ok(codec(request).signin_csrf(nonce), csrf):
        return signin_form(request, next, "The form expired or was not sent from this page: please sign in again.",
                           403)
    key = hash_token(token.strip())
    found = await lookup_token(ctx, key)
    if found is None or web_role(found[1]) is None:
        return signin_form(request, next, "Unknown or revoked token.", 401)
    value, _ = codec(request).issue(key, found[0])
    response = RedirectResponse(_safe_next(next), status_code=303)
    response.headers.append("set-cookie", cookie_header(COOKIE, value, max_age_s=ctx.config.web.session_max_age_s,
                                                        secure=ctx.config.web.secure_cookie))
    response.headers.append("set-cookie", cookie_header(SIGNIN_COOKIE, "", max_age_s=0,
                                                        secure=ctx.config.web.secure_cookie, path="/signin"))
    return response


@router.post("/signout")
async def signout(request: Request, _: PostDep) -> Response:
    """End the session in this browser."""
    response = RedirectResponse("/signin", status_code=303)
    response.headers.append("set-cookie", cookie_header(COOKIE, "", max_age_s=0,
                                                        secure=request.app.state.ctx.config.web.secure_cookie))
    return response


def _back(request: Request, fallback: str, message: str) -> Response:
    """After an action: htmx gets the message, a plain form goes back to the page."""
    if request.headers.get("hx-request") == "true":
        return HTMLResponse(f'<p class="notice" role="status">{message}</p>')
    return RedirectResponse(f"{fallback}?done={quote(message)}", status_code=303)


@router.post("/alerts/acknowledge")
async def acknowledge_alert(request: Request, user: OperatorPostDep, key: Annotated[str, Form(max_length=200)],
                            comment: Annotated[str, Form(max_length=2000)] = "") -> Response:
    """An operator acknowledges an active alert with a comment (an alert_events row)."""
    ctx: ServerContext = request.app.state.ctx
    try:
        await run_in_threadpool(acknowledge, ctx, key, user.name, comment)
    except SlopewatchError as exc:
        raise PageError(409 if "not active" in str(exc) else 404, str(exc)) from None
    request.app.state.web_fragments.invalidate()
    return _back(request, "/alerts", f"acknowledged {key}")


@router.post("/epochs/{epoch_id}/promote")
async def promote(epoch_id: int, request: Request, _: OperatorPostDep,
                  reprocess_later: Annotated[bool, Form()] = False) -> Response:
    """Make an epoch the reference (as `slopewatch server reference promote`)."""
    try:
        requeued = await run_in_threadpool(promote_reference, request.app.state.ctx, epoch_id,
                                           reprocess_later=reprocess_later)
    except SlopewatchError as exc:
        raise PageError(404 if "does not exist" in str(exc) else 409, str(exc)) from None
    request.app.state.web_fragments.invalidate()
    return _back(request, f"/epochs/{epoch_id}",
                 f"epoch {epoch_id} is the reference" + (f"; requeued {len(requeued)}" if requeued else ""))


@router.post("/epochs/{epoch_id}/requeue")
async def requeue(epoch_id: int, request: Request, _: OperatorPostDep) -> Response:
    """Run every stage of an epoch again (the REST API's reprocess)."""
    out = await run_in_threadpool(api_epochs.reprocess, epoch_id, request.app.state.ctx, "admin")
    request.app.state.web_fragments.invalidate()
    return _back(request, f"/epochs/{epoch_id}", f"epoch {epoch_id} requeued ({out.state})")
