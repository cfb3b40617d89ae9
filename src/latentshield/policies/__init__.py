"""Policies beyond data-collection noise: demonstrators that read privileged state."""

from latentshield.policies.base import PrivilegedPolicy
from latentshield.policies.mppi import DEMO_START, MPPIConfig, MPPIPolicy, demo_overrides

__all__ = ["DEMO_START", "MPPIConfig", "MPPIPolicy", "PrivilegedPolicy", "demo_overrides"]
