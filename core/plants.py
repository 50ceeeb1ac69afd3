"""The plant a name selects: the chain (core.plant, the controller's own discretisation: a
twin), the PyElastica Cosserat rod with its clamp at element 0's centre (core.plant_elastica,
the independent judge whose statics are the model's to 0.0015 rad), or the same rod with
PyElastica's ordinary end clamp (``elastica-endclamp``: element 0 rigid, the arm's first ds
never bends, so its statics miss the model's by 0.11-0.16 in the error metric at 10-30 kPa:
a plant that is *not* the controller's model, about as far off as a real arm's model is;
issue 34, docs/results.md "Issue 34").

Its own module so that neither plant imports the other: the Cosserat rod uses the chain's
regulator and rig perturbation (core.plant), and this picks between them.
"""

from __future__ import annotations

import numpy as np

from core.params import RigParams
from core.plant import Plant

__all__ = ["PLANTS", "ELASTICA_PLANTS", "make_plant", "is_elastica", "plant_for", "state_vector",
           "rotations_of_state"]

PLANTS = ("chain", "elastica", "elastica-endclamp")
# The Cosserat rods, and whether each centres its clamp on element 0 (core.plant_elastica).
ELASTICA_PLANTS = {"elastica": True, "elastica-endclamp": False}


def is_elastica(name: str) -> bool:
    """Whether ``name`` is one of the PyElastica rods (targets are its own settled shapes)."""
    return name in ELASTICA_PLANTS


def make_plant(name: str, rig: RigParams, n_nodes: int | None = None):
    """The plant called ``name`` (one of ``PLANTS``) for ``rig``: ``"chain"`` is ``Plant``,
    ``"elastica"`` and ``"elastica-endclamp"`` the Cosserat rod of ``core.plant_elastica``
    (the optional extra ``.[elastica]``; a missing PyElastica is a ValueError that says what
    to install) with its clamp centred on element 0 or at the rod's end."""
    if name == "chain":
        return Plant(rig, n_nodes)
    if name in ELASTICA_PLANTS:
        try:
            from core.plant_elastica import ElasticaPlant
        except ImportError as exc:
            raise ValueError(str(exc)) from exc
        return ElasticaPlant(rig, n_nodes, centred_clamp=ELASTICA_PLANTS[name])
    raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {name!r}")


def plant_for(params: RigParams):
    """The twin's plant: the planar chain (core/plant.py), or the 3D chain for a rig whose
    muscles leave the plane (core/plant3d.py)."""
    if params.planar:
        return Plant(params)
    from core.plant3d import Plant3D

    return Plant3D(params)


def state_vector(plant) -> np.ndarray:
    """What the truth channel carries of the plant's shape: theta (n,) of the planar chain, the
    segments' rotation matrices (9n,) of the 3D one, whole (a rotation vector is ambiguous
    near pi, which a rod curled back up reaches; ``rotations_of_state`` undoes it)."""
    if isinstance(plant, Plant):
        return plant.theta.copy()
    return np.asarray(plant.rotations, float).ravel().copy()


def rotations_of_state(state: np.ndarray) -> np.ndarray:
    """(n, 3, 3) segment frames from a 3D plant's state vector (9n,)."""
    return np.asarray(state, float).reshape(-1, 3, 3).copy()
