"""deploy.site: the site plan (every agent on exactly one host) and what ``microfab host`` starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from bus.keys import Keys
from deploy.site import HostSettings, assign, host_addresses, host_specs, load_plan, router_spec
from fabcore.errors import ScenarioError
from tests.conftest import REPO

PAPER = REPO / "scenarios" / "paper.toml"
HOSTS = '''
[[hosts]]
name = "infra"
router = "tls/10.0.0.1:7447"
blackboard = "bb"
[[hosts]]
name = "floor"
router = "tls/10.0.0.2:7447"
plant = true
robots = "all"
[[hosts]]
name = "office"
router = "tls/office.lan:7447"
machines = "all"
orders = ["O1"]
'''


def plan_file(tmp_path: Path, hosts: str = HOSTS) -> Path:
    p = tmp_path / "site.toml"
    p.write_text(f'scenario = "{PAPER}"\n{hosts}', encoding="utf-8")
    return p


def test_plan_assigns_every_agent_once_and_hosts_connect_to_their_own_router_first(tmp_path: Path) -> None:
    plan, scenario = load_plan(plan_file(tmp_path))
    a = assign(plan, scenario)
    assert a["floor"].robots == ["R1", "R2"] and a["office"].machines == ["M1", "M2", "M3"]
    assert host_addresses(plan) == {"infra": ["10.0.0.1"], "floor": ["10.0.0.2"], "office": ["office.lan"]}
    st = HostSettings(plan=plan, scenario=scenario, name="floor", secure=tmp_path / "sec")
    specs = host_specs(st, Keys(scenario.site))
    assert [s.name for s in specs] == ["plant", "robot-R1", "robot-R2"]
    argv = list(specs[1].argv)
    connects = [argv[i + 1] for i, x in enumerate(argv) if x == "--connect"]
    assert connects == ["tls/10.0.0.2:7447", "tls/10.0.0.1:7447", "tls/office.lan:7447"]
    r = list(router_spec(st).argv)
    assert r[r.index("--listen") + 1] == "tls/10.0.0.2:7447" and r[r.index("--host") + 1] == "floor"
    assert [r[i + 1] for i, x in enumerate(r) if x == "--connect"] == ["tls/10.0.0.1:7447", "tls/office.lan:7447"]
    infra = host_specs(HostSettings(plan=plan, scenario=scenario, name="infra"), Keys(scenario.site))
    assert [s.name for s in infra] == ["blackboard"] and infra[0].ready_key == "fab/demo/alive/blackboard/bb"


@pytest.mark.parametrize(("hosts", "message"), [
    (HOSTS.replace('orders = ["O1"]', 'orders = []'), "orders O1 on no host"),
    (HOSTS.replace('orders = ["O1"]', 'orders = ["O1", "O9"]'), "O9 not in the scenario"),
    (HOSTS.replace('machines = "all"', 'machines = "all"\nrobots = ["R1"]'), "R1 on two hosts"),
    (HOSTS.replace('blackboard = "bb"', 'plant = true'), "exactly one host runs the plant"),
    (HOSTS.replace('name = "office"', 'name = "infra"'), "uniquely"),
    (HOSTS.replace('blackboard = "bb"', 'blackbored = "bb"'), "blackbored"),
])
def test_bad_plans_are_refused_naming_the_problem(tmp_path: Path, hosts: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        load_plan(plan_file(tmp_path, hosts))


def test_unknown_host_is_named(tmp_path: Path) -> None:
    plan, _ = load_plan(plan_file(tmp_path))
    with pytest.raises(ScenarioError, match="no host 'nowhere'"):
        plan.host("nowhere")
