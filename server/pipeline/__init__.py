"""Photogrammetric stages: pure functions over arrays and small frozen dataclasses."""
