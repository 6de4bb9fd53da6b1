"""Shared fixtures: small diagrams without Meshcat or the pick page."""

from __future__ import annotations

import pytest

from diagram.config import Config


def bare_config(**sections) -> Config:
    """The robot in the cabin, no stereo, selector or reach, no Meshcat."""
    cfg = Config(with_stereo=False, with_selector=False, with_reach=False)
    return cfg.with_overrides(meshcat={"enabled": False}, **sections)


def full_config(**sections) -> Config:
    """Every system, no Meshcat, no page."""
    return Config().with_overrides(meshcat={"enabled": False},
                                   **sections)


@pytest.fixture
def bare():
    return bare_config()
