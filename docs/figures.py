"""Regenerate the model figures: .venv/bin/python docs/figures.py"""

from __future__ import annotations

from pathlib import Path

from app.cli.plots import plot_shapes
from core.params import load_rig
from core.statics import StaticsSolver

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    rig = load_rig()
    solver = StaticsSolver(rig)
    pressures = [0, 5, 10, 20, 30]
    shapes = [solver.solve((p * 1e3, 0.0)) for p in pressures]
    plot_shapes(shapes, [f"P1 = {p} kPa" for p in pressures], HERE / "img" / "static_shapes.png",
                title="Static shapes, muscle 1 pressurised (Table 1 rod)")
    print("wrote", HERE / "img" / "static_shapes.png")
