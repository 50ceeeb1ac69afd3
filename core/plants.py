"""The plant a name selects: the chain (core.plant, the controller's own discretisation: a
twin) or the PyElastica Cosserat rod (core.plant_elastica, the independent judge).

Its own module so that neither plant imports the other: the Cosserat rod uses the chain's
regulator and rig perturbation (core.plant), and this picks between them.
"""

from __future__ import annotations

from core.params import RigParams
from core.plant import Plant

__all__ = ["PLANTS", "make_plant"]

PLANTS = ("chain", "elastica")


def make_plant(name: str, rig: RigParams, n_nodes: int | None = None):
    """The plant called ``name`` (one of ``PLANTS``) for ``rig``: ``"chain"`` is ``Plant``,
    ``"elastica"`` the Cosserat rod of ``core.plant_elastica`` (the optional extra
    ``.[elastica]``; a missing PyElastica is a ValueError that says what to install)."""
    if name == "chain":
        return Plant(rig, n_nodes)
    if name == "elastica":
        try:
            from core.plant_elastica import ElasticaPlant
        except ImportError as exc:
            raise ValueError(str(exc)) from exc
        return ElasticaPlant(rig, n_nodes)
    raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {name!r}")
