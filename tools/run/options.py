"""What `up`, `demo` and `study` share of the system they start: the dashboard's modes, the
secure profile's endpoint and roles, the learners' instance names.

Options only: importing this module imports none of the services' machinery (the dashboard's
modes are its viewers' own, a module of options; the Zenoh options are built when a check
runs), so that the commands' --help stays quick.
"""

from __future__ import annotations

from pathlib import Path

from taskpref.schemas.topology import MONITOR
from taskpref.services.dashboard.viewers import MODES as DASHBOARD_MODES

__all__ = [
    "DASHBOARD_MODES",
    "SECURE_ENDPOINT",
    "SECURE_OWN_ROLE",
    "check_secure_roles",
    "learner_instances",
    "started_roles",
]

SECURE_ENDPOINT = "tls/localhost:7447"  # the router's certificate names localhost
# The role of `up`'s own client, which waits for the others and asks the learner; those of
# what it starts: started_roles.
SECURE_OWN_ROLE = MONITOR


def started_roles(*, ui: bool) -> tuple[str, ...]:
    """The roles of the processes `up` and `demo` start, in the topology's start order
    (schemas/topology.py); with --ui the page's process (role ui) is the dialogue and the
    session's capture."""
    from taskpref.schemas.topology import start_order

    return tuple(role for stage in start_order(page=ui) for role in stage)


def check_secure_roles(secure: Path, robot: str, endpoint: str, *, ui: bool) -> None:
    """The certificate, key and config in `secure` of each process `up` starts (with --ui
    or not) and of its own client; ValueError naming the first that is missing, expired,
    of another CA or robot (`taskpref study` checks them too, before its router starts)."""
    from taskpref.services.runtime import ZenohOptions

    for role in (*started_roles(ui=ui), SECURE_OWN_ROLE):
        option = "listen" if role == "router" else "connect"
        ZenohOptions(secure=secure, role=role, robot=robot,
                     mode="router" if role == "router" else None, **{option: (endpoint,)})


def learner_instances(n: int) -> list[str]:
    """The instance names of `--learners n`: main (the single learner's), l2, l3, ..."""
    return ["main", *(f"l{i}" for i in range(2, n + 1))]
