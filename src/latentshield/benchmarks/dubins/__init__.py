"""Image-based Dubins-car benchmarks (latent-cbf-paper §6.1, anysafe-paper §V-A)."""

from latentshield.benchmarks.dubins.spec import Circle, DubinsSpec, dubins_anysafe, dubins_gap

__all__ = ["Circle", "DubinsSpec", "dubins_anysafe", "dubins_gap"]
