"""The tests keep their NLP cache in a folder of their own (removed at the end), never in the user's."""

import os
import shutil
import tempfile

import pytest

_CACHE = tempfile.mkdtemp(prefix="oed_test_cache_")
os.environ["OED_CACHE_DIR"] = _CACHE  # before any test, so `oed` subprocesses inherit it too


@pytest.fixture(scope="session", autouse=True)
def _remove_test_cache():
    yield
    shutil.rmtree(_CACHE, ignore_errors=True)
