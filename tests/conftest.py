"""Suite-wide fixtures."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Compile the controller's numba kernels (or load numba's cache) once, up front:
    processes the tests start (``python -m columba.gcs.cli`` from this directory) load the same
    cache instead of each compiling on its own while a test waits."""
    from columba.planner.swarm.control import warm_up

    warm_up()
