"""Web test fixtures: a monitored site and clients of the real app (in process, cookies kept like a browser)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.api.app import create_app
from server.context import ServerContext
from tests.server.conftest import db_url, pg_url  # noqa: F401  (each backend: SQLite and PostgreSQL)
from tests.server.factory import LiveServer
from tests.web.sitedata import Site, make_site


@pytest.fixture
def site(tmp_path: Path) -> Iterator[Site]:
    """A site with five epochs (the first the reference), series, alerts, telemetry and two tokens."""
    s = make_site(tmp_path, f"sqlite:///{tmp_path / 'server.db'}")
    yield s
    s.ctx.close()


def csrf_of(html: str) -> str:
    """The CSRF value a page carries (meta tag, else a hidden field)."""
    m = re.search(r'name="csrf-token" content="([^"]+)"', html) or re.search(r'name="csrf" value="([^"]+)"', html)
    assert m, "no CSRF value on the page"
    return m.group(1)


def sign_in(client: httpx.Client, token: str, next_url: str = "/") -> None:
    """Sign in through the form as a browser would."""
    form = client.get("/signin")
    r = client.post("/signin", data={"token": token, "csrf": csrf_of(form.text), "next": next_url},
                    follow_redirects=False)
    assert r.status_code == 303, r.text


@pytest.fixture
def app(site: Site) -> Iterator[Any]:
    """The app (API and pages) of the site, on a reader's engine as `slopewatch server serve` opens it."""
    ctx = ServerContext.open(site.ctx.config_path or "", read_only_engine=True)
    yield create_app(ctx)
    ctx.close()


@pytest.fixture
def live(app: Any) -> Iterator[LiveServer]:
    """The app served by uvicorn on a loopback port."""
    with LiveServer(app) as server:
        yield server


@pytest.fixture
def client(live: LiveServer) -> Iterator[httpx.Client]:
    """A client of the served app, not signed in; keeps cookies like a browser and follows redirects."""
    with httpx.Client(base_url=live.url, timeout=20.0, follow_redirects=True) as c:
        yield c


@pytest.fixture
def viewer(site: Site, client: httpx.Client) -> httpx.Client:
    """The client signed in with a read token."""
    sign_in(client, site.viewer)
    return client


@pytest.fixture
def operator(site: Site, client: httpx.Client) -> httpx.Client:
    """The client signed in with an admin token."""
    sign_in(client, site.operator)
    return client
