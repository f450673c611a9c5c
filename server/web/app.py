"""Mount the web pages on the FastAPI app: routes, static files, session codec, caches, sign-in redirect."""

from __future__ import annotations

import html
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from server.context import ServerContext
from server.web import actions, pages
from server.web.auth import PageError, SignInRequired
from server.web.fragments import MapWarmer, fragment_cache
from server.web.mapview import OverlayCache
from server.web.render import HERE, render
from server.web.session import SessionCodec, load_key


class CachedStatic(StaticFiles):
    """The vendored and own static files, cacheable for a day (they change only with a release)."""

    def file_response(self, *args: object, **kwargs: object) -> Response:
        """A file response with a Cache-Control header."""
        response = super().file_response(*args, **kwargs)  # type: ignore[arg-type]
        response.headers["Cache-Control"] = "public, max-age=86400"
        return response


def mount_web(app: FastAPI, ctx: ServerContext) -> None:
    """Add the pages to the app (the JSON API under /api/v1 stays Bearer-only)."""
    app.state.web_codec = SessionCodec(load_key(ctx), ctx.config.web.session_max_age_s)
    app.state.web_overlays = OverlayCache()
    app.state.web_fragments = fragment_cache(ctx, MapWarmer(ctx, app.state.web_overlays))

    @app.exception_handler(SignInRequired)
    async def _sign_in(request: Request, exc: SignInRequired) -> Response:
        target = f"/signin?next={quote(exc.next_url, safe='/')}"
        if request.headers.get("hx-request") == "true":
            return Response(status_code=401, headers={"HX-Redirect": target})
        return RedirectResponse(target, status_code=303)

    @app.exception_handler(PageError)
    async def _page_error(request: Request, exc: PageError) -> Response:
        message = html.escape(str(exc.detail))
        if request.headers.get("hx-request") == "true":
            return HTMLResponse(f'<p class="error" role="alert">{message}</p>', status_code=exc.status_code)
        body = render("error.html", title=f"Error {exc.status_code}", message=str(exc.detail), user=None,
                      path=request.url.path, site_id=ctx.site.site_id)
        return HTMLResponse(body, status_code=exc.status_code)

    app.include_router(actions.router)
    app.include_router(pages.router)
    app.mount("/static", CachedStatic(directory=HERE / "static"), name="static")
