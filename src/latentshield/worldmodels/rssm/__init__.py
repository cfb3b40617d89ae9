"""The RSSM backend (Dreamer-style recurrent state-space model)."""

from latentshield.worldmodels.rssm.config import RSSMConfig
from latentshield.worldmodels.rssm.model import RSSMWorldModel

__all__ = ["RSSMConfig", "RSSMWorldModel"]
