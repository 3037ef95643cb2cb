"""Session-wide test set-up: keep Rerun (and other XDG users) out of the real home directory
(notes/middleware.md pitfall 9). The package is installed editable, so no sys.path changes."""

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _xdg_tmp(tmp_path_factory):
    base = tmp_path_factory.mktemp("xdg")
    old = {k: os.environ.get(k) for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME")}
    for k in old:
        os.environ[k] = str(base / k.lower())
    yield
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
