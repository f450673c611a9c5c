"""heap.limit_arenas: glibc's arena cap for the surface stage's threads."""

from __future__ import annotations

import platform

import pytest

from server.pipeline.heap import limit_arenas


def test_limit_arenas_refuses_less_than_one():
    with pytest.raises(ValueError, match="arenas 0"):
        limit_arenas(0)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt's arena cap is glibc's")
def test_glibc_takes_the_arena_cap():
    assert limit_arenas() is True
