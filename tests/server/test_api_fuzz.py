"""The API fuzzed from its own OpenAPI schema with schemathesis: no 5xx, responses match the schema."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import pytest
import schemathesis  # a dev dependency: missing, this test errors instead of skipping quietly
from hypothesis import HealthCheck, settings

from server.api.app import create_app
from server.api.deps import FailureLimiter
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.worker import process_available
from server.tokens import create_token
from tests.server.factory import T0, LiveServer, make_server, upload_pair


@dataclass
class Live:
    """A served API with data and tokens."""

    url: str
    admin: str
    app: Any


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    tmp = tmp_path_factory.mktemp("fuzz")
    ctx = make_server(tmp, f"sqlite:///{tmp / 's.db'}")
    for i in range(2):
        upload_pair(ctx, T0 + timedelta(hours=i), i)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    process_available(ctx)
    admin = create_token(ctx, "fuzz", "admin")
    app = create_app(ctx)
    # schemathesis sends wrong tokens on purpose and expects 401 each time; the limit is tested in test_access.py
    app.state.auth_failures = FailureLimiter(free=10**9)
    with LiveServer(app) as server:
        yield Live(server.url, admin, app)
    ctx.close()


def test_fuzz_every_operation_with_an_admin_token(live: Live) -> None:
    """Each operation: generated requests give no 5xx and responses conform to the schema."""
    from hypothesis import given

    schema = schemathesis.openapi.from_dict(live.app.app.openapi())
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10
    statuses: list[int] = []
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(max_examples=5, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                  database=None)
        def run(case: Any) -> None:
            response = case.call_and_validate(base_url=live.url,
                                              headers={"Authorization": f"Bearer {live.admin}"})
            statuses.append(response.status_code)

        run()
    assert max(statuses) < 500 and 200 in statuses and any(400 <= s < 500 for s in statuses)


def test_every_operation_refuses_a_missing_token(live: Live) -> None:
    import httpx
    spec = live.app.app.openapi()
    for path, methods in spec["paths"].items():
        for method in methods:
            url = live.url + path.replace("{epoch_id}", "1").replace("{name}", "preview_left.png") \
                .replace("{station_id}", "box-left").replace("{point_id}", "p1")
            response = httpx.request(method.upper(), url)
            if path == "/health":
                assert response.status_code == 200
            else:
                assert response.status_code == 401, (method, path, response.text)
                assert response.json()["error"]["reason"].startswith("missing token")
