"""Image-based PushT keep-out benchmarks on gym-pusht (``pusht-keepout``, ``pusht-anysafe``).

Groundwork: specs, the env, frames, the `Benchmark` and a scripted demonstrator; gym-pusht is
the optional extra ``latentshield[pusht]``, imported only when an env is built or a frame drawn.
"""

from latentshield.benchmarks.pusht.spec import PushTSpec, pusht_anysafe, pusht_keepout

__all__ = ["PushTSpec", "pusht_anysafe", "pusht_keepout"]
