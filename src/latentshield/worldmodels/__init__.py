"""World models behind one `WorldModel` protocol."""

from latentshield.worldmodels.base import LatentState, WorldModel, detach_state, index_state

__all__ = ["LatentState", "WorldModel", "detach_state", "index_state"]
