import pytest

import mg_env.objects as O


@pytest.fixture
def isolated_library(tmp_path, monkeypatch):
    """Fresh cache and empty user library for one test, and no stale in-process assets."""
    monkeypatch.setenv("MG_ENV_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MG_ENV_LIBRARY", str(tmp_path / "library"))
    O.load_asset.cache_clear()
    yield
    O.load_asset.cache_clear()
