"""Sign-in, roles, the session cookie and CSRF on every POST; the JSON API stays Bearer-only."""

from __future__ import annotations

from typing import Any

from httpx import Client
from sqlalchemy import select

from server.db.models import AlertEvent
from server.tokens import revoke_token
from server.web.session import COOKIE
from tests.web.conftest import csrf_of, sign_in
from tests.web.sitedata import Site

PAGES = ["/", "/map", "/series", "/series/point/p1", "/series/zone/lobe", "/alerts", "/stations", "/epochs"]
KEY = "lobe-displacement/zone:lobe"


def test_every_page_sends_a_stranger_to_sign_in(client: Client) -> None:
    """No page, fragment or data document without a session; the sign-in page keeps where to go next."""
    for url in [*PAGES, "/web/fragments/status", "/web/data/series/point/p1.json", "/web/series/p1.csv"]:
        r = client.get(url, follow_redirects=False)
        assert r.status_code == 303, url
        assert r.headers["location"].startswith("/signin?next=" + url.split("?")[0]), url
    r = client.get("/web/fragments/alerts", headers={"HX-Request": "true"}, follow_redirects=False)
    assert r.status_code == 401 and r.headers["HX-Redirect"].startswith("/signin")


def test_sign_in_sets_an_httponly_samesite_cookie_and_not_the_token(site: Site, client: Client) -> None:
    """The cookie is HttpOnly and SameSite=Strict and holds no secret token."""
    form = client.get("/signin")
    r = client.post("/signin", data={"token": site.viewer, "csrf": csrf_of(form.text), "next": "/alerts"},
                    follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/alerts"
    cookies = [v for k, v in r.headers.multi_items() if k == "set-cookie" and v.startswith(COOKIE + "=")]
    assert len(cookies) == 1
    assert "HttpOnly" in cookies[0] and "SameSite=Strict" in cookies[0]
    assert site.viewer not in cookies[0]
    for url in PAGES:
        assert client.get(url).status_code == 200, url


def test_sign_in_refuses_a_wrong_token_and_a_forged_form(site: Site, client: Client) -> None:
    """A wrong token gets 401; a sign-in POST without the form's CSRF value gets 403 and no session."""
    form = client.get("/signin")
    r = client.post("/signin", data={"token": "swr_nonsense", "csrf": csrf_of(form.text)}, follow_redirects=False)
    assert r.status_code == 401 and "Unknown or revoked token" in r.text
    client.cookies.clear()
    r = client.post("/signin", data={"token": site.viewer, "csrf": "x" * 43}, follow_redirects=False)
    assert r.status_code == 403
    assert COOKIE not in r.headers.get("set-cookie", "")
    assert client.get("/", follow_redirects=False).status_code == 303


def test_next_after_sign_in_stays_on_this_server(site: Site, client: Client) -> None:
    """An open redirect through ?next= is refused."""
    for bad in ("https://evil.example/", "//evil.example/x", "/\\evil.example"):
        client.cookies.clear()
        form = client.get("/signin")
        r = client.post("/signin", data={"token": site.viewer, "csrf": csrf_of(form.text), "next": bad},
                        follow_redirects=False)
        assert r.headers["location"] == "/", bad


def test_a_forged_or_tampered_cookie_is_no_session(site: Site, viewer: Client) -> None:
    """Changing one character of the cookie ends the session."""
    value = viewer.cookies[COOKIE]
    payload, _, sig = value.rpartition(".")
    viewer.cookies.clear()
    viewer.cookies.set(COOKIE, payload + "." + ("A" if sig[0] != "A" else "B") + sig[1:])
    assert viewer.get("/", follow_redirects=False).status_code == 303


def test_revoking_the_token_ends_its_web_session(site: Site, app: Any, viewer: Client) -> None:
    """The role is looked up again (through the token cache), so a revoked token's session stops."""
    assert viewer.get("/alerts").status_code == 200
    revoke_token(site.ctx, "hazard-manager")
    app.state.tokens._entries.clear()  # skip the cache's few seconds
    assert viewer.get("/alerts", follow_redirects=False).status_code == 303


def test_a_viewer_cannot_acknowledge_promote_or_requeue(site: Site, viewer: Client) -> None:
    """Operator actions need an admin token's session: 403 for a viewer, even with a valid CSRF value."""
    page = viewer.get("/alerts")
    assert "Acknowledge</button>" not in page.text
    csrf = csrf_of(page.text)
    assert viewer.post("/alerts/acknowledge", data={"csrf": csrf, "key": KEY, "comment": "x"}).status_code == 403
    e = site.epoch_ids[-1]
    assert viewer.post(f"/epochs/{e}/promote", data={"csrf": csrf}).status_code == 403
    assert viewer.post(f"/epochs/{e}/requeue", data={"csrf": csrf}).status_code == 403
    with site.ctx.sessions() as session:
        assert session.scalars(select(AlertEvent).where(AlertEvent.kind == "acknowledged")).all() == []


def test_every_post_needs_the_sessions_csrf_value(site: Site, operator: Client) -> None:
    """Without or with a wrong CSRF value an operator's POST is refused and changes nothing."""
    for data in ({"key": KEY, "comment": "x"}, {"key": KEY, "comment": "x", "csrf": "wrong"}):
        assert operator.post("/alerts/acknowledge", data=data).status_code == 403
    assert operator.post("/signout", data={}).status_code == 403
    with site.ctx.sessions() as session:
        assert session.scalars(select(AlertEvent).where(AlertEvent.kind == "acknowledged")).all() == []
    # the header form (what htmx sends) works as well as the field
    csrf = csrf_of(operator.get("/alerts").text)
    r = operator.post("/alerts/acknowledge", data={"key": KEY, "comment": "checked"},
                      headers={"X-CSRF-Token": csrf, "HX-Request": "true"})
    assert r.status_code == 200 and "acknowledged" in r.text


def test_an_operator_acknowledges_an_alert_with_a_comment(site: Site, operator: Client) -> None:
    """The acknowledgement is an alert_events row naming who and why, shown in the table and the history."""
    page = operator.get("/alerts")
    r = operator.post("/alerts/acknowledge", data={"csrf": csrf_of(page.text), "key": KEY,
                                                   "comment": "field team on site"})
    assert r.status_code == 200  # followed the redirect back to /alerts
    assert "by operator-anna" in r.text and "field team on site" in r.text
    with site.ctx.sessions() as session:
        (ack,) = session.scalars(select(AlertEvent).where(AlertEvent.kind == "acknowledged")).all()
        assert (ack.alert_key, ack.operator, ack.comment, ack.level) == (KEY, "operator-anna", "field team on site",
                                                                         "alert")
    fragment = operator.get("/web/fragments/alerts").text
    assert "by operator-anna" in fragment


def test_acknowledging_an_unknown_alert_names_it(site: Site, operator: Client) -> None:
    """A clear error naming the key."""
    csrf = csrf_of(operator.get("/alerts").text)
    r = operator.post("/alerts/acknowledge", data={"csrf": csrf, "key": "nope/x", "comment": ""})
    assert r.status_code == 404 and "alert &#39;nope/x&#39; does not exist" in r.text
    assert r.headers["content-type"].startswith("text/html")


def test_the_json_api_stays_bearer_only(site: Site, viewer: Client) -> None:
    """A session cookie opens no /api/v1 route; the Bearer token still does."""
    assert viewer.get("/api/v1/epochs").status_code == 401
    r = viewer.get("/api/v1/epochs", headers={"Authorization": f"Bearer {site.viewer}"})
    assert r.status_code == 200


def test_operator_promotes_and_requeues_through_the_service(site: Site, operator: Client) -> None:
    """Promote makes the epoch the reference; requeue queues it; both with the CSRF value."""
    from server.db.models import Epoch, Job
    from server.reference import reference_epoch

    e = site.epoch_ids[2]
    page = operator.get(f"/epochs/{e}")
    assert "Promote to reference" in page.text
    csrf = csrf_of(page.text)
    r = operator.post(f"/epochs/{e}/promote", data={"csrf": csrf})
    assert r.status_code == 200 and f"epoch {e} is the reference" in r.text
    assert reference_epoch(site.ctx) == e
    r = operator.post(f"/epochs/{site.epoch_ids[3]}/requeue", data={"csrf": csrf})
    assert r.status_code == 200
    with site.ctx.sessions() as session:
        assert session.scalar(select(Job.state).where(Job.epoch_id == site.epoch_ids[3])) == "queued"
        assert session.get(Epoch, site.epoch_ids[3]).state == "queued"  # type: ignore[union-attr]


def test_sign_out_ends_the_session(operator: Client) -> None:
    """After sign-out the pages ask for sign-in again."""
    csrf = csrf_of(operator.get("/").text)
    r = operator.post("/signout", data={"csrf": csrf}, follow_redirects=False)
    assert r.status_code == 303
    assert operator.get("/", follow_redirects=False).status_code == 303


def test_sign_in_twice_in_one_browser(site: Site, client: Client) -> None:
    """Signing in again (another token) replaces the role."""
    sign_in(client, site.viewer)
    assert "(viewer)" in client.get("/").text
    client.cookies.clear()
    sign_in(client, site.operator)
    assert "(operator)" in client.get("/").text


def test_fragments_from_memory_still_check_the_session(site: Site, app: Any, viewer: Client) -> None:
    """The fast path serves a fragment only to a verified cookie whose token is still valid."""
    first = viewer.get("/web/fragments/status")
    assert first.status_code == 200 and 'aria-label="System status"' in first.text
    again = viewer.get("/web/fragments/status")  # now from memory (token and fragments cached)
    assert again.status_code == 200 and again.headers["content-security-policy"].startswith("default-src 'self'")
    revoke_token(site.ctx, "hazard-manager")
    app.state.tokens._entries.clear()  # skip the cache's few seconds
    r = viewer.get("/web/fragments/status", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/signin")
