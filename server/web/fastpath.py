"""ASGI fast path for what is polled most: /health and the page fragments, served from memory.

Like the REST API's displacement/latest fast path, a request whose answer is already built (and, for a
fragment, whose session cookie verifies and whose token is in the token cache) is written without entering
FastAPI's routing; anything else goes through the normal routes. Every page response also gets the
security headers: a Content-Security-Policy that lets a page load nothing from another origin.
"""

from __future__ import annotations

import time
from typing import Any

from server.web.fragments import FRAGMENTS, Fragments
from server.web.session import COOKIE, SessionCodec, WebSession, read_cookie, web_role

FRAGMENT_PREFIX = "/web/fragments/"
CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
       "connect-src 'self'; font-src 'self'; object-src 'none'; frame-ancestors 'none'; base-uri 'self'; "
       "form-action 'self'")
PAGE_HEADERS = [(b"content-security-policy", CSP.encode()), (b"x-content-type-options", b"nosniff"),
                (b"referrer-policy", b"same-origin"), (b"x-frame-options", b"DENY")]


class WebFastPath:
    """ASGI wrapper: cached /health and fragments; security headers on everything outside /api/."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self._verified: dict[str, WebSession] = {}  # cookie value -> its verified session (HMAC checked once)

    @property
    def state(self) -> Any:
        """The wrapped app's state."""
        return self.inner.state

    @property
    def app(self) -> Any:
        """The FastAPI app inside (for its OpenAPI document)."""
        return self.inner.app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        """Serve from memory when possible, else hand over (adding the page headers)."""
        if scope["type"] != "http":
            await self.inner(scope, receive, send)
            return
        path: str = scope["path"]
        if scope["method"] == "GET":
            hit = self._health() if path == "/health" else \
                self._fragment(scope, path[len(FRAGMENT_PREFIX):]) if path.startswith(FRAGMENT_PREFIX) else None
            if hit is not None:
                await send({"type": "http.response.start", "status": 200, "headers": hit[1]})
                await send({"type": "http.response.body", "body": hit[0]})
                return
        if path.startswith("/api/"):
            await self.inner(scope, receive, send)
            return

        async def send_with_headers(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *PAGE_HEADERS]}
            await send(message)

        await self.inner(scope, receive, send_with_headers)

    def _health(self) -> tuple[bytes, list[tuple[bytes, bytes]]] | None:
        state = self.state
        if not state.ctx.config.api.public_health:
            return None
        snap = state.status.peek()
        if snap is None:
            return None
        body: bytes = snap.health
        return body, [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]

    def _fragment(self, scope: dict[str, Any], name: str) -> tuple[bytes, list[tuple[bytes, bytes]]] | None:
        if name not in FRAGMENTS:
            return None
        cookie = None
        for key, value in scope["headers"]:
            if key == b"cookie":
                cookie = read_cookie(value.decode("latin-1"), COOKIE)
                break
        if not cookie:
            return None
        state = self.state
        session = self._verified.get(cookie)
        if session is None or session.expires_at < time.time():
            codec: SessionCodec = state.web_codec
            session = codec.verify(cookie)
            if session is None:
                return None
            if len(self._verified) > 10_000:
                self._verified.clear()
            self._verified[cookie] = session
        role = web_role(state.tokens.cached_role(session.token_sha256, state.ctx))
        if role is None:
            return None
        frags: Fragments | None = state.web_fragments.peek()
        if frags is None:
            return None
        body = frags.html[(name, role)]
        return body, [(b"content-type", b"text/html; charset=utf-8"), (b"content-length", str(len(body)).encode()),
                      (b"cache-control", b"no-store"), *PAGE_HEADERS]
