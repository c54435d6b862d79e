"""Fixtures of the tests that run services as processes on one router."""

from __future__ import annotations

import pytest
from system_support import System, free_port, robot_name


@pytest.fixture(scope="module")
def router_endpoint(tmp_path_factory):
    """One router for the module, on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with System(endpoint, "router", tmp_path_factory.mktemp("router")) as system:
        system.start_router()
        yield endpoint


@pytest.fixture
def system(router_endpoint, tmp_path, request):
    """Services of the test's own robot on the module's router, all stopped at the end."""
    robot = robot_name(request)
    with System(router_endpoint, robot, tmp_path) as s:
        yield s
