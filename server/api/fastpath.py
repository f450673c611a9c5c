"""The most polled document, GET /api/v1/displacement/latest: a shared cache and an ASGI fast path.

The document is rebuilt at most once per TTL by one background refresh (stale-while-revalidate: callers
keep getting the previous document, at most a few TTLs old, while it is rebuilt). When the bearer token is
in the token cache, the fast path writes the response without entering FastAPI's routing; anything else
(a cold cache, an unknown token, a conditional request) goes through the normal route.
"""

from __future__ import annotations

import asyncio
import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from server.api.deps import TOKEN_CACHE_S
from server.tokens import hash_token

LATEST_PATH = "/api/v1/displacement/latest"


@dataclass(frozen=True)
class Entry:
    """One built document (None when no epoch is processed yet) with its ETag."""

    built_at: float
    body: bytes | None
    etag: str


class LatestCache:
    """Single-flight, stale-while-revalidate cache of one document built by a blocking function."""

    def __init__(self, build: Callable[[], bytes | None], ttl_s: float, max_stale_s: float) -> None:
        self.build = build
        self.ttl_s = ttl_s
        self.max_stale_s = max_stale_s
        self.entry: Entry | None = None
        self._task: asyncio.Task[Entry] | None = None

    async def _refresh(self) -> Entry:
        body = await run_in_threadpool(self.build)
        entry = Entry(time.monotonic(), body, f'"{hashlib.sha256(body).hexdigest()[:32]}"' if body else "")
        self.entry = entry
        return entry

    def _start_refresh(self) -> asyncio.Task[Entry]:
        if self._task is None or self._task.done():
            self._task = asyncio.ensure_future(self._refresh())
            # a failed background refresh is seen by the next get(); retrieve it so asyncio does not warn
            self._task.add_done_callback(lambda t: t.cancelled() or t.exception())
        return self._task

    def peek(self) -> Entry | None:
        """The current entry if usable without waiting (starting a refresh when it is stale)."""
        entry = self.entry
        if entry is None:
            return None
        age = time.monotonic() - entry.built_at
        if age > self.ttl_s:
            self._start_refresh()
        return entry if age <= self.max_stale_s else None

    async def get(self) -> Entry:
        """A usable entry, waiting for a build when there is none."""
        entry = self.peek()
        if entry is not None:
            return entry
        return await self._start_refresh()


class LatestFastPath:
    """ASGI wrapper around the FastAPI app."""

    def __init__(self, app: FastAPI) -> None:
        self.app = app

    @property
    def state(self) -> Any:
        """The wrapped app's state."""
        return self.app.state

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        """Serve the cached document or hand over to FastAPI."""
        if scope["type"] == "http" and scope["method"] == "GET" and scope["path"] == LATEST_PATH:
            response = self._cached(scope)
            if response is not None:
                await send({"type": "http.response.start", "status": 200, "headers": response[1]})
                await send({"type": "http.response.body", "body": response[0]})
                return
        await self.app(scope, receive, send)

    def _cached(self, scope: dict[str, Any]) -> tuple[bytes, list[tuple[bytes, bytes]]] | None:
        auth = None
        for name, value in scope["headers"]:
            if name == b"if-none-match":
                return None
            if name == b"authorization":
                auth = value
        if auth is None or auth[:7].lower() != b"bearer ":
            return None
        entry = self.app.state.tokens.cached_role(hash_token(auth[7:].decode("latin-1").strip()), self.app.state.ctx)
        if entry is None:
            return None
        cache: LatestCache = self.app.state.latest
        doc = cache.peek()
        if doc is None or doc.body is None:
            return None
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(doc.body)).encode()),
                   (b"etag", doc.etag.encode()), (b"cache-control", f"private, max-age={cache.ttl_s:g}".encode())]
        return doc.body, headers


__all__ = ["TOKEN_CACHE_S", "Entry", "LatestCache", "LatestFastPath"]
