"""Shared fixtures: the default sim rig and its statics."""

from __future__ import annotations

import pytest

from core.params import load_rig
from core.statics import StaticsSolver


@pytest.fixture(scope="session")
def rig():
    return load_rig()


@pytest.fixture(scope="session")
def statics(rig):
    return StaticsSolver(rig)
