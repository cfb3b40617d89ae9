"""A fake LeRobot policy for `test_lerobot_policy` (importable as ``lerobot_fake`` once the tests
folder is on sys.path, e.g. ``--policy lerobot:lerobot_fake:make_fake``).

`FakeLeRobotPolicy` has LeRobot's policy interface (``reset``, ``select_action``,
``predict_action_chunk``, an action queue of ``n_action_steps`` refilled from a predicted chunk,
a ``config`` with ``input_features`` and ``normalization_mapping``) and checks that its batch
looks like LeRobot's: ``observation.images.*`` float32 (B, 3, H, W) in [0, 1] and
``observation.state`` float32 (B, D). Its actions, in its normalised space, steer towards the
image's brightest column (``mode="bright"``: −1 leftmost … +1 rightmost, times `gain`) or are a
constant; step k of a chunk adds ``k * ramp``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import torch


@dataclass(frozen=True)
class Feature:
    """LeRobot's ``PolicyFeature``: a feature type and a shape."""

    type: str
    shape: tuple[int, ...]


@dataclass
class FakeConfig:
    """The parts of LeRobot's ``PreTrainedConfig`` the adapter reads."""

    input_features: dict[str, Feature] = field(default_factory=dict)
    normalization_mapping: dict[str, str] = field(default_factory=dict)
    chunk_size: int = 4
    n_action_steps: int = 2


class FakeLeRobotPolicy(torch.nn.Module):
    """A LeRobot-style policy with an action queue (see the module docstring)."""

    name = "fake"

    def __init__(self, *, cameras: tuple[str, ...] = ("observation.images.top",),
                 image_shape: tuple[int, int, int] = (3, 16, 16), state_dim: int = 2,
                 action_dim: int = 1, chunk_size: int = 4, n_action_steps: int = 2,
                 mode: str = "bright", constant: float = 0.0, gain: float = 0.8,
                 ramp: float = 0.0, declare: bool = True) -> None:
        super().__init__()
        features = {cam: Feature("VISUAL", image_shape) for cam in cameras}
        features["observation.state"] = Feature("STATE", (state_dim,))
        self.config = FakeConfig(input_features=features if declare else {},
                                 chunk_size=chunk_size, n_action_steps=n_action_steps)
        self.cameras, self.action_dim, self.mode = cameras, action_dim, mode
        self.constant, self.ramp, self.state_dim = float(constant), float(ramp), state_dim
        self.gain = torch.nn.Parameter(torch.tensor(float(gain)))
        self.chunk_calls = 0
        self.batches: list[dict] = []
        self.reset()

    def reset(self) -> None:
        self._action_queue: deque[torch.Tensor] = deque([], maxlen=self.config.n_action_steps)

    def _check(self, batch: dict) -> None:
        for cam in self.cameras:
            img = batch[cam]
            assert img.dtype == torch.float32 and img.ndim == 4 and img.shape[1] == 3, img.shape
            assert 0.0 <= float(img.min()) and float(img.max()) <= 1.0
        state = batch["observation.state"]
        assert state.dtype == torch.float32 and state.shape == (img.shape[0], self.state_dim)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """batch → chunk (B, chunk_size, A) in the policy's normalised space."""
        self._check(batch)
        self.chunk_calls += 1
        self.batches.append(batch)
        img = batch[self.cameras[0]]
        b, w = img.shape[0], img.shape[-1]
        if self.mode == "bright":
            column = img.mean(dim=1).amax(dim=1).argmax(dim=-1).float()  # (B,)
            first = self.gain * (2.0 * column / max(w - 1, 1) - 1.0)
        else:
            first = torch.full((b,), self.constant)
        steps = torch.arange(self.config.chunk_size, dtype=torch.float32) * self.ramp
        chunk = first[:, None] + steps[None, :]  # (B, H)
        return chunk[..., None].expand(b, self.config.chunk_size, self.action_dim).clone()

    @torch.no_grad()
    def select_action(self, batch: dict) -> torch.Tensor:
        """batch → action (B, A): the next of the queued chunk, refilled when empty."""
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch)[:, :self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()


def make_fake() -> FakeLeRobotPolicy:
    """The policy ``eval-filter --policy lerobot:lerobot_fake:make_fake`` loads."""
    return FakeLeRobotPolicy()


def make_fake_chunked():
    """A ready nominal: chunk mode with min/max action stats (the policy's ±1 → ±0.5)."""
    from latentshield.policies.lerobot import LeRobotNominal

    return LeRobotNominal(FakeLeRobotPolicy(ramp=0.1), chunked=True,
                          stats={"action": {"min": [-0.5], "max": [0.5]}})


def make_out_of_range() -> FakeLeRobotPolicy:
    """A policy whose constant action 1.5 lies outside the env's [-1, 1] (no stats)."""
    return FakeLeRobotPolicy(mode="constant", constant=1.5)
