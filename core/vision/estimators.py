"""The estimator a rig takes: the planar marker estimator (core/vision/estimator.py) for a
planar rig's one camera, the two-camera one (core/vision/estimator3d.py) for a rig whose
muscles sit around the backbone (issue 38). The loop process and the web process build theirs
here, so both see the same kind."""

from __future__ import annotations

from core.params import RigParams

__all__ = ["estimator_for"]


def estimator_for(rig: RigParams):
    """A fresh estimator for ``rig``: ``estimate(frame) -> StateEstimate``."""
    if rig.planar:
        from core.vision.estimator import MarkerEstimator

        return MarkerEstimator(rig)
    from core.vision.estimator3d import StereoStateEstimator

    return StereoStateEstimator.for_rig(rig)
