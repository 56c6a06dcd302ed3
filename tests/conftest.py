import fcntl
from contextlib import contextmanager

import pytest

import mg_env.objects as O
from mg_env.cache import LOCK_FILE


@pytest.fixture
def isolated_library(tmp_path, monkeypatch):
    """Fresh cache and empty user library for one test, and no stale in-process assets."""
    monkeypatch.setenv("MG_ENV_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MG_ENV_LIBRARY", str(tmp_path / "library"))
    O.load_asset.cache_clear()
    yield
    O.load_asset.cache_clear()


@pytest.fixture
def held_lock():
    """What a running long job holds on its output folder (mg_env.cache): the lock, with its owner's line."""
    @contextmanager
    def hold(folder, owner="pid 12345 since now"):
        with open(folder / LOCK_FILE, "a+") as held:
            fcntl.flock(held, fcntl.LOCK_EX)
            held.write(owner + "\n")
            held.flush()
            yield
    return hold


@pytest.fixture
def observe():
    """The first observation of a hand's env on one object (seed 0): what an agent's `act` reads."""
    from mg_env.envs.grasp_env import MultiGraspEnv

    def first(hand: str, obj: str) -> dict:
        env = MultiGraspEnv(hand=hand, objects=[obj], split=None, metrics=None)
        try:
            return env.reset(seed=0, options={"object": obj})[0]
        finally:
            env.close()
    return first
