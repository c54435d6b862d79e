"""The topology is declared once (schemas/topology.py); what is made from it agrees with it:
the docs' role table, the start order of `up` and of the systemd units, the services'
subscriptions and tokens."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from taskpref.schemas.keys import CHANNELS, RPCS
from taskpref.schemas.shipped import DEPLOY_DIR
from taskpref.schemas.topology import (
    ALL,
    ASKED,
    ROLES,
    ROUTER,
    START_ORDER,
    Role,
    role_names,
    start_order,
)

ROOT = Path(__file__).resolve().parent.parent
HEADER = "| role | publishes"


def docs_table() -> tuple[Path, list[list[str]]]:
    """The role table of the docs (README.md or docs/): its rows, cells stripped."""
    found = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        lines = path.read_text().splitlines()
        for n, line in enumerate(lines):
            if line.startswith(HEADER):
                rows = []
                for row in lines[n + 2:]:
                    if not row.startswith("|"):
                        break
                    rows.append([c.strip() for c in row.strip().strip("|").split("|")])
                found.append((path, rows))
    assert len(found) == 1, f"expected one role table ({HEADER} ...) in the docs, found" \
        f" {[str(p) for p, _ in found]}"
    return found[0]


def _names(cell: str, every: tuple[str, ...]) -> set[str]:
    if cell in ("every channel", "every rpc"):
        return set(every)
    if cell == "everything":
        return {ALL}
    return {name.strip().removeprefix("rpc/") for name in cell.split(",") if name.strip()}


def test_the_docs_role_table_is_the_declared_one():
    path, rows = docs_table()
    table = {re.match(r"[a-z]+", row[0])[0]: row for row in rows}
    assert set(table) == set(role_names()), f"{path}: the table's roles"
    assert table[ROUTER][1].startswith("everything")
    for name, role in ROLES.items():
        _, publishes, subscribes, answers, asks = table[name]
        assert _names(publishes, CHANNELS) == set(role.publishes), f"{path}: {name} publishes"
        assert _names(subscribes, CHANNELS) == set(role.subscribes), f"{path}: {name} subscribes"
        assert _names(answers, RPCS) == set(role.serves), f"{path}: {name} answers"
        assert _names(asks, ASKED) == set(role.queries), f"{path}: {name} asks"


def test_a_role_is_checked_and_two_make_one():
    with pytest.raises(ValueError, match="role publishes \\['speach'\\]"):
        Role(publishes=("speach",))
    both = ROLES["capture"] | ROLES["dialogue"]
    assert both.publishes == ("demo", "action", "error", "answer", "speech")
    assert both.waits_for == ("learner", "dialogue")
    assert (both | Role(tokens=("dialogue",))).waits_for == ("learner",)  # it is the dialogue
    assert ROLES["ui"].waits_for == ("learner",) and ROLES["ui"].tokens == ("dialogue",)
    assert ROLES["recorder"].subscription_keys("r1") == ["taskpref/r1/**"]
    assert ROLES["capture"].subscription_keys("r1", "s1") == ["taskpref/r1/s1/question"]


def test_the_start_order_starts_everyone_once_after_whom_they_wait_for():
    for page in (False, True):
        stages = start_order(page=page)
        started = [r for stage in stages for r in stage]
        assert len(started) == len(set(started)) and started[0] == ROUTER
        for n, stage in enumerate(stages):
            for role in stage:
                if role == ROUTER:
                    continue
                before = {r for s in stages[:n + 1] for r in s}
                assert set(ROLES[role].waits_for) <= before, (role, page)
    assert start_order(page=True) == (("router",), ("recorder",), ("dashboard", "learner", "ui"))
    assert start_order() == START_ORDER


def _after(unit: str) -> set[str]:
    """The taskpref units a systemd unit is ordered after, by role."""
    text = (DEPLOY_DIR / "systemd" / f"taskpref-{unit}@.service").read_text()
    return {m for line in text.splitlines() if line.startswith("After=")
            for m in re.findall(r"taskpref-([a-z]+)@%i\.service", line)}


def test_the_systemd_units_start_in_the_declared_order():
    units = {p.name.removeprefix("taskpref-").partition("@")[0]
             for p in (DEPLOY_DIR / "systemd").glob("taskpref-*@.service")}
    for n, stage in enumerate(START_ORDER):
        for role in stage:
            if role in units:
                earlier = {r for s in START_ORDER[:n] for r in s if r in units}
                assert _after(role) == earlier, role
