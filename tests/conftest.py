"""The test tiers (tests/tiers.py, docs/development.md "Test tiers"), the shipped task and
user, and the fixtures of the tests that run services as processes on one router."""

from __future__ import annotations

import pytest
from helpers import free_endpoint, robot_name
from system_support import System
from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_user
from tiers import (  # noqa: F401 (the tiers' hooks and guard, for every test)
    processes_only_in_tiers,
    pytest_collection_finish,
    pytest_collection_modifyitems,
    pytest_configure,
    pytest_runtest_makereport,
)


@pytest.fixture(scope="session")
def task():
    """The shipped default task (a Task is immutable: one for the whole session)."""
    return load_task(default_task_path())


@pytest.fixture(scope="session")
def user(task):
    """The first shipped virtual user ("classic")."""
    return load_user(default_user_paths()[0], task)


@pytest.fixture(scope="module")
def router_endpoint(tmp_path_factory):
    """One router for the module, on a free loopback port."""
    endpoint = free_endpoint()
    with System(endpoint, "router", tmp_path_factory.mktemp("router")) as system:
        system.start_router()
        yield endpoint


@pytest.fixture
def system(router_endpoint, tmp_path, request):
    """Services of the test's own robot on the module's router, all stopped at the end."""
    robot = robot_name(request)
    with System(router_endpoint, robot, tmp_path) as s:
        yield s
