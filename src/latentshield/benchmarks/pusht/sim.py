"""gym-pusht, imported lazily: the simulator the PushT benchmarks wrap, and its state.

gym-pusht (the optional extra ``latentshield[pusht]``: pymunk, pygame, shapely) is imported
only when a PushT env is built or a PushT frame is drawn, so ``import latentshield`` does not
need it; `gym_pusht_env` raises an `ImportError` naming the extra where it is missing. Before
pygame is first imported, SDL is pointed at its dummy video and audio drivers and pygame's
banner is silenced (``os.environ.setdefault``: a caller's own setting wins), so nothing needs a
display.

`place` puts a simulator at a state exactly (angle first, then position, velocities zero; no
physics step), `read_state` reads it back as gym-pusht's state observation does (the angle
wrapped to [0, 2π)).
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Any

import numpy as np

__all__ = ["EXTRA_HINT", "gym_pusht_env", "place", "pusht_module", "read_state"]

#: How to install what the PushT benchmarks need.
EXTRA_HINT = "pip install 'latentshield[pusht]' (gym-pusht>=0.1.8)"


@lru_cache(maxsize=1)
def pusht_module() -> Any:
    """The module ``gym_pusht.envs.pusht`` (imported once, headless)."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        from gym_pusht.envs import pusht
    except ImportError as err:
        raise ImportError(f"the PushT benchmarks need gym-pusht, which is not installed "
                          f"({err}): {EXTRA_HINT}") from err
    return pusht


def gym_pusht_env(damping: float = 0.0) -> Any:
    """A fresh gym-pusht ``PushTEnv`` (state observations), reset once so that its space
    exists."""
    env = pusht_module().PushTEnv(obs_type="state", render_mode="rgb_array",
                                  damping=float(damping))
    env.reset(seed=0)
    return env


def place(env: Any, state: np.ndarray) -> None:
    """Put gym-pusht env `env` (anything with its ``agent`` and ``block`` bodies, each in a
    space) at `state` (5,) exactly, at rest: no physics step runs (unlike
    gym-pusht's ``reset_to_state``, which sets the angle after the position and so moves the
    block's origin, then steps)."""
    s = np.asarray(state, dtype=np.float64)
    block, agent = env.block, env.agent
    block.angle = float(s[4])
    block.position = (float(s[2]), float(s[3]))
    block.velocity = (0.0, 0.0)
    block.angular_velocity = 0.0
    agent.position = (float(s[0]), float(s[1]))
    agent.velocity = (0.0, 0.0)
    block.space.reindex_shapes_for_body(block)
    agent.space.reindex_shapes_for_body(agent)


def read_state(env: Any) -> np.ndarray:
    """The state (5,) float64 of gym-pusht env `env`: agent x, y, block x, y, block angle in
    [0, 2π) (gym-pusht's ``obs_type="state"`` observation)."""
    a, b = env.agent.position, env.block.position
    return np.array([a[0], a[1], b[0], b[1], env.block.angle % (2 * np.pi)], dtype=np.float64)
