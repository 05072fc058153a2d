"""The replica protocol's pure rules (blackboard/replica.py) and the replica keys' place in the ACL."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from blackboard.replica import (
    REQUEST_ADAPTER,
    ReplicaEntry,
    Replicate,
    Sync,
    chunks,
    missing_acks,
    primary,
    refuses_replicate,
)
from bus.authz import Principal, rights_for
from bus.keyexpr import includes
from bus.keys import Keys


def test_the_primary_is_the_smallest_id_alive() -> None:
    assert primary("bb-b", []) == "bb-b"
    assert primary("bb-b", ["bb-a"]) == "bb-a"
    assert primary("bb-a", ["bb-b", "bb-c"]) == "bb-a"


def test_a_serving_replica_refuses_entries_from_a_larger_id_only() -> None:
    assert refuses_replicate("bb-a", serving=True, sender="bb-b")
    assert not refuses_replicate("bb-a", serving=False, sender="bb-b")  # still syncing: the sender is the primary
    assert not refuses_replicate("bb-b", serving=True, sender="bb-a")
    assert not refuses_replicate("bb-a", serving=True, sender="bb-a")


def test_missing_acks_are_the_alive_replicas_that_did_not_confirm() -> None:
    assert missing_acks({"bb-b", "bb-c"}, {"bb-b"}) == {"bb-c"}
    assert missing_acks(set(), {"bb-x"}) == set()


def test_chunks_split_by_size_and_answer_an_empty_store() -> None:
    assert list(chunks([])) == [[]]
    es = [ReplicaEntry(key=f"fab/s/task/T{i}", value="x" * 100, ts=f"{i}/ab") for i in range(10)]
    parts = list(chunks(es, max_bytes=300))
    assert [e for p in parts for e in p] == es and all(1 <= len(p) <= 3 for p in parts)
    tomb = ReplicaEntry(key="fab/s/task/T1", value=None, ts="5/ab")
    assert list(chunks([tomb], max_bytes=1)) == [[tomb]]


def test_requests_are_a_tagged_union_and_timestamps_are_checked() -> None:
    assert isinstance(REQUEST_ADAPTER.validate_json(Sync(sender="bb-a").model_dump_json()), Sync)
    r = Replicate(sender="bb-a", entries=[ReplicaEntry(key="fab/s/scenario", value="{}", ts="1/ff")])
    assert REQUEST_ADAPTER.validate_json(r.model_dump_json()) == r
    with pytest.raises(ValidationError):
        ReplicaEntry(key="fab/s/scenario", value="{}", ts="far-future")


def test_only_blackboards_declare_and_query_replica_keys() -> None:
    k = Keys("demo")
    mine = k.blackboard_replica("bb-a")
    bb = rights_for(Principal("blackboard", "bb-a"), k)
    assert any(includes(e, mine) for e in bb.declare_queryable)
    assert not any(includes(e, k.blackboard_replica("bb-b")) for e in bb.declare_queryable)
    assert any(includes(e, k.blackboard_replica("bb-b")) for e in bb.query)
    for p in (Principal("robot", "R1"), Principal("machine", "M1"), Principal("order", "O1"),
              Principal("plant", "plant"), Principal("launcher", "launcher"), Principal("viewer", "viewer")):
        r = rights_for(p, k)
        for exprs in (r.declare_queryable, r.query, r.read_queries, r.put):
            assert not any(includes(e, mine) for e in exprs), (p, exprs)


def test_every_replica_host_publishes_the_scenario_idempotently() -> None:
    import asyncio
    from pathlib import Path

    from blackboard.client import Blackboard
    from blackboard.memory import memory_blackboard
    from bus.memory import MemoryNetwork
    from deploy.site import publish_scenario
    from fabcore.scenario import load_scenario

    scenario = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml")
    other = scenario.model_copy(update={"name": "another"})

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, scenario.site, server_id="bb-a"), net.bus(scenario.site) as bus:
            bb = Blackboard(bus)
            first = await publish_scenario(bb, scenario)
            assert await publish_scenario(bb, scenario) == first  # left as it is
            replaced = await publish_scenario(bb, other)
            assert replaced != first
            got = await bb.get(bus.keys.scenario())
            assert got is not None and got.v.name == "another"

    asyncio.run(asyncio.wait_for(main(), 30))


def test_a_site_plan_refuses_two_replicas_with_one_id() -> None:
    from deploy.site import SitePlan

    hosts = [{"name": "a", "router": "tcp/10.0.0.1:7447", "blackboard": "bb", "plant": True},
             {"name": "b", "router": "tcp/10.0.0.2:7447", "blackboard": "bb"}]
    with pytest.raises(ValidationError, match="distinct ids"):
        SitePlan.model_validate({"scenario": "x.toml", "hosts": hosts})
    hosts[1]["blackboard"] = "bb-b"
    plan = SitePlan.model_validate({"scenario": "x.toml", "hosts": hosts})
    assert [h.blackboard for h in plan.hosts] == ["bb", "bb-b"]
