"""Real peers for tests: skip on a developer machine when absent, fail loudly in CI."""

from __future__ import annotations

import os

import pytest

IN_CI = os.environ.get("CI", "").lower() == "true"


def require_peer(available: bool, what: str) -> None:
    """Skip a test whose real peer is missing on a developer machine; fail it in CI."""
    if available:
        return
    if IN_CI:
        pytest.fail(f"{what} is required in CI (CI=true) but is not available", pytrace=False)
    pytest.skip(f"{what} not available on this machine")
