"""Session fixtures: the tiny worlds several test modules share, each built once per session.

A tiny world is a store collected with random actions at 16² images (seed 0), the tiny RSSM
trained on it and tiny margins trained on that world model; `TinyWorlds` builds each piece the
first time a module asks for it, keyed by what it is built from, so modules that used to
rebuild the same world now share one. Shared folders are read-only to tests: a module that
writes next to them or changes them copies what it needs into its own folder first
(`TinyWorlds.copy`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

#: (benchmark, episodes, max steps) of the worlds modules share
ANYSAFE_40x30 = ("dubins-anysafe", 40, 30)  # test_worldmodel, test_value, test_anysafe_closed_loop
GAP_16x20 = ("dubins-gap", 16, 20)  # test_run_integrity, test_workspace


def _config_key(config) -> str:
    return json.dumps(config.to_dict(), sort_keys=True)


class TinyWorlds:
    """Stores, world models and margins built at most once per session (see the module)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._built: dict[tuple, Path] = {}

    def _folder(self, world: tuple[str, int, int]) -> Path:
        env, episodes, max_steps = world
        return self.root / f"{env}-{episodes}x{max_steps}"

    def store(self, world: tuple[str, int, int]) -> Path:
        """The store of `world` = (benchmark, episodes, max_steps): random actions, seed 0,
        16² images."""
        from latentshield.data import collect

        key = ("store", world)
        if key not in self._built:
            env, episodes, max_steps = world
            out = self._folder(world) / "store"
            collect(env, "random", episodes=episodes, out=out, max_steps=max_steps, seed=0,
                    env_overrides={"image_size": 16})
            self._built[key] = out
        return self._built[key]

    def world_model(self, world: tuple[str, int, int]) -> Path:
        """The tiny RSSM run (P = 2, A = 1, a quarter of the episodes held out) on `world`'s
        store."""
        from latentshield.worldmodels.rssm import RSSMConfig
        from latentshield.worldmodels.train import train_world_model

        key = ("wm", world)
        if key not in self._built:
            store = self.store(world)
            out = self._folder(world) / "wm"
            train_world_model(store, out, RSSMConfig.tiny(proprio_dim=2, action_dim=1,
                                                          holdout_fraction=0.25))
            self._built[key] = out
        return self._built[key]

    def margin(self, world: tuple[str, int, int], config) -> Path:
        """The margin run of `config` (a margin config) on `world`'s world model, no figure."""
        from latentshield.margins.train import train_margin

        key = ("margin", world, _config_key(config))
        if key not in self._built:
            wm = self.world_model(world)
            digest = hashlib.sha1(_config_key(config).encode()).hexdigest()[:10]
            out = self._folder(world) / f"margin-{config.kind}-{digest}"
            train_margin(wm, out, config, figure=False)
            self._built[key] = out
        return self._built[key]

    @staticmethod
    def copy(run: Path, to: Path) -> Path:
        """A copy of the shared folder `run` at `to` (a run's digest covers its contents only,
        so the copy is the same upstream run)."""
        shutil.copytree(run, to)
        return to


@pytest.fixture(scope="session")
def tiny_worlds(tmp_path_factory) -> TinyWorlds:
    """The session's `TinyWorlds`."""
    return TinyWorlds(tmp_path_factory.mktemp("tiny-worlds"))


@pytest.fixture(scope="session")
def anysafe40_store(tiny_worlds) -> Path:
    """dubins-anysafe, 40 random episodes of at most 30 steps."""
    return tiny_worlds.store(ANYSAFE_40x30)


@pytest.fixture(scope="session")
def anysafe40_wm(tiny_worlds) -> Path:
    """The tiny world model on `anysafe40_store`."""
    return tiny_worlds.world_model(ANYSAFE_40x30)


@pytest.fixture(scope="session")
def anysafe40_projector(tiny_worlds) -> Path:
    """`ProjectorConfig.tiny()` on `anysafe40_wm`."""
    from latentshield.margins import ProjectorConfig

    return tiny_worlds.margin(ANYSAFE_40x30, ProjectorConfig.tiny())


@pytest.fixture(scope="session")
def anysafe40_classifier(tiny_worlds) -> Path:
    """`ClassifierConfig.tiny()` on `anysafe40_wm`."""
    from latentshield.margins import ClassifierConfig

    return tiny_worlds.margin(ANYSAFE_40x30, ClassifierConfig.tiny())


@pytest.fixture(scope="session")
def gap16_store(tiny_worlds) -> Path:
    """dubins-gap, 16 random episodes of at most 20 steps."""
    return tiny_worlds.store(GAP_16x20)


@pytest.fixture(scope="session")
def gap16_wm(tiny_worlds) -> Path:
    """The tiny world model on `gap16_store`."""
    return tiny_worlds.world_model(GAP_16x20)
