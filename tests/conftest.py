"""The tests keep their NLP cache in a folder of their own (removed at the end), never in the user's, and run
with the signal dispositions of a command started at a terminal, however the suite itself was started.

Fixtures shared by several test modules live here: `client`, a local dask cluster."""

import os
import shutil
import signal
import tempfile

import pytest

_CACHE = tempfile.mkdtemp(prefix="oed_test_cache_")
os.environ["OED_CACHE_DIR"] = _CACHE  # before any test, so `oed` subprocesses inherit it too


def pytest_configure(config):
    """A suite started in the background (`cmd &` in a script leaves SIGINT ignored) or under nohup (SIGHUP
    ignored) hands those dispositions to every process it starts, and `oed` rightly keeps a signal it was told
    to ignore; the signal tests are about a command at a terminal, so the suite's processes (each xdist worker
    runs this too) and their children start from the defaults."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_DFL)


@pytest.fixture(scope="session", autouse=True)
def _remove_test_cache():
    yield
    shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(scope="module")
def client():
    """One local cluster of two worker processes for a module's tests, made as `oed study` makes it."""
    from oed.study import client as dask_client  # deferred: distributed is heavy, and most modules never ask

    with dask_client(workers=2) as c:
        yield c
