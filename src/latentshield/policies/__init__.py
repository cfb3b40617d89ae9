"""Policies beyond data-collection noise: demonstrators that read privileged state.

`PrivilegedPolicy` is the protocol of a policy that reads the env's ``info``. A benchmark's own
demonstrator lives with the benchmark and is built through its interface,
``benchmarks.get(spec).demonstrator(spec)`` (for the Dubins car the MPPI planner,
`latentshield.benchmarks.dubins.mppi`); `goal_seeking` is a proportional goal-seeking nominal and
`diffusion` the trained diffusion policy.
"""

from latentshield.policies.base import PrivilegedPolicy

__all__ = ["PrivilegedPolicy"]
