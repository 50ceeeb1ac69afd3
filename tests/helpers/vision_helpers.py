"""Shared shapes and rigs for the vision tests."""

from __future__ import annotations

import dataclasses

import numpy as np

from core.kinematics import make_grid
from core.params import RigParams


def rig_with(camera: dict | None = None, vision: dict | None = None) -> RigParams:
    rig = RigParams()
    return rig.replace(camera=dataclasses.replace(rig.camera, **(camera or {})),
                       vision=dataclasses.replace(rig.vision, **(vision or {})))


def shape(rig: RigParams, tip_rad: float, wiggle: float = 0.0) -> np.ndarray:
    """A smooth theta (n,) on the grid: curvature growing along s, ending at ``tip_rad``."""
    grid = make_grid(rig)
    u = grid.s_nodes / grid.length_m
    return tip_rad * u**1.5 + wiggle * np.sin(3 * np.pi * u)


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))
