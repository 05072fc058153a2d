"""fabcore/checks.py: the floor checks at load, one failing file per rule, and `microfab scenario check|put`."""

from __future__ import annotations

import asyncio
import copy
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from agents.robot.params import RobotParams
from blackboard.memory import memory_blackboard
from blackboard.scenario import load_scenario_for_process
from bus.memory import MemoryNetwork
from deploy import cli
from fabcore.checks import DOCK_CLEAR_M, ScenarioCheckFailed, check_scenario, estimate_order, makespan_lower_bound_s
from fabcore.errors import BusTimeout, ScenarioError
from fabcore.generate import scenario_to_toml
from fabcore.scenario import Scenario, load_scenario, parse_scenario
from tests.conftest import REPO

PAPER = REPO / "scenarios" / "paper.toml"
Data = dict[str, Any]


def paper_data() -> Data:
    return tomllib.loads(PAPER.read_text())


def write(tmp_path: Path, data: Data, name: str = "bad.toml") -> Path:
    """``data`` as a TOML file (through the models, checks off, so that only the floor checks can fail)."""
    p = tmp_path / name
    p.write_text(scenario_to_toml(parse_scenario(data, checks=False)))
    return p


@pytest.fixture(autouse=True)
def _quiet_cli_logging(monkeypatch: pytest.MonkeyPatch) -> None:
    # deploy.cli.main configures the root logger (basicConfig(force=True)); keep pytest's capture intact.
    monkeypatch.setattr(cli, "setup_logging", lambda *a, **k: None)


def test_the_shipped_scenarios_pass_without_warnings() -> None:
    for path in sorted((REPO / "scenarios").glob("*.toml")):
        report = check_scenario(load_scenario(path))
        assert report.findings == (), (path.name, [str(f) for f in report.findings])


def test_the_busy_radius_mirrors_the_robots() -> None:
    assert RobotParams().dock_clear_m == DOCK_CLEAR_M


def _move_start(rid: str, x: float, y: float) -> Callable[[Data], None]:
    def f(d: Data) -> None:
        next(r for r in d["robots"] if r["id"] == rid)["start"] = {"x_m": x, "y_m": y, "yaw_rad": 0.0}

    return f


def _wall_in_m1(d: Data) -> None:  # three walls around M1's dock (3.0, 3.0): the open side faces the machine
    d["walls"] = [{"id": "W1", "x_m": 3.0, "y_m": 2.6, "size_x_m": 1.4, "size_y_m": 0.1},
                  {"id": "W2", "x_m": 2.35, "y_m": 3.2, "size_x_m": 0.1, "size_y_m": 1.2},
                  {"id": "W3", "x_m": 3.65, "y_m": 3.2, "size_x_m": 0.1, "size_y_m": 1.2}]


def _station_on_machine(d: Data) -> None:
    d["stations"][0].update(x_m=3.0, y_m=3.6)


def _machine_in_wall(d: Data) -> None:
    d["walls"] = [{"id": "W9", "x_m": 5.9, "y_m": 1.0, "size_x_m": 0.2, "size_y_m": 2.0}]


def _dock_in_other_machine(d: Data) -> None:
    d["machines"][2]["dock"] = {"x_m": 5.6, "y_m": 2.9, "yaw_rad": 0.0}  # M3's dock inside M2


def _docks_together(d: Data) -> None:
    d["machines"][2].update(y_m=2.0)  # M3 just below M2, its dock 0.3 m from M2's
    d["machines"][2]["dock"] = {"x_m": 5.0, "y_m": 2.7, "yaw_rad": 0.0}
    d["machines"][2]["size_y_m"] = 0.6


def _same_start(d: Data) -> None:
    d["robots"][1]["start"] = dict(d["robots"][0]["start"])


def _unoffered_step(d: Data) -> None:
    d["products"][0]["routing"] = ["mill", "polish"]


def _edge_start(d: Data) -> None:
    d["robots"][0]["start"] = {"x_m": 1.1, "y_m": 0.05}


# rule, change, the element named, words of the message
FAILING = [
    ("start_clear", _move_start("R1", 5.6, 3.0), "robot R1", "start (5.60, 3.00) is inside machine M2"),
    ("start_clear", _edge_start, "robot R1", "from the floor edge"),
    ("dock_clear", _dock_in_other_machine, "machine M3", "dock (5.60, 2.90) is inside machine M2"),
    ("footprint", _station_on_machine, "station IN1", "footprint overlaps machine M1"),
    ("footprint", _machine_in_wall, "machine M3", "footprint overlaps wall W9"),
    ("dock_spacing", _docks_together, "machine M3", "from the dock of machine M2, closer than δ"),
    ("start_spacing", _same_start, "robot R2", "0.00 m from robot R1's start"),
    ("parking", _move_start("R1", 3.0, 2.7), "robot R1", "from the dock of machine M1, closer than δ"),
    ("reachable", _wall_in_m1, "machine M1", "cannot be reached from the free floor"),
    ("reachable", _move_start("R1", 5.6, 3.55), "robot R1", "closer than the chassis radius to machine M2"),
    ("routing", _unoffered_step, "product micromotor", "routing step 2 'polish' is offered by no machine"),
]


@pytest.mark.parametrize(("rule", "change", "element", "words"), FAILING, ids=[f"{f[0]}-{f[2]}" for f in FAILING])
def test_one_failing_file_per_rule(tmp_path: Path, capsys: pytest.CaptureFixture[str], rule: str,
                                   change: Callable[[Data], None], element: str, words: str) -> None:
    d = paper_data()
    change(d)
    bad = write(tmp_path, d)
    with pytest.raises(ScenarioCheckFailed) as info:
        load_scenario(bad)
    assert [f.rule for f in info.value.findings] == [rule], [str(f) for f in info.value.findings]
    assert str(bad) in str(info.value) and f"{element}: " in str(info.value) and words in str(info.value)
    assert cli.main(["scenario", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{element}: " in err and words in err and str(bad) in err


def test_the_issue_s_third_robot_loads_with_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # issue 12: a third robot at (1.1, 2.0) stood within 0.8 m of both parking spots and deadlocked the cell.
    d = paper_data()
    d["robots"].append({"id": "R3", "start": {"x_m": 1.1, "y_m": 2.0}})
    p = write(tmp_path, d, "three.toml")
    assert cli.main(["scenario", "check", str(p)]) == 0
    out = capsys.readouterr().out
    assert "ok" in out
    assert "warning: robot R3: start is 0.45 m from robot R1's start, within 0.8 m" in out


def test_budget_and_due_warnings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = paper_data()
    d["orders"][0].update(budget=15.0, due_s=20.0)
    p = write(tmp_path, d, "poor.toml")
    load_scenario(p)  # loads: warnings only
    assert cli.main(["scenario", "check", str(p)]) == 0
    out = capsys.readouterr().out
    assert "warning: order O1: budget 15 is below the cheapest plan 34.71" in out
    assert "warning: order O1: due at 20 s, before its fastest possible completion at 24.3 s" in out


def test_the_cheapest_and_fastest_plan_of_the_paper_order() -> None:
    s = load_scenario(PAPER)
    est = estimate_order(s, s.orders[0])
    assert est is not None
    # Both parts on M2 (mill 10 s at 1.0/s, cheaper than M3's 12 s); IN1 and IN2 via M2's dock to OUT.
    assert est.processing_cost == pytest.approx(20.0)
    in1, in2, m2, m3, out = (0.85, 0.7), (0.85, 3.3), (5.0, 3.0), (5.0, 1.0), (3.0, 0.9)

    def d(a: tuple[float, float], b: tuple[float, float]) -> float:
        return float(((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5)

    assert est.transport_cost == pytest.approx(d(in1, m2) + d(in2, m2) + 2 * d(m2, out))
    # Fastest: part 0 from IN1 over M3 (12 s, but closer), part 1 from IN2 over M2 (10 s); at v_max 0.5 m/s.
    part0 = min((d(in1, m2) + d(m2, out)) / 0.5 + 10.0, (d(in1, m3) + d(m3, out)) / 0.5 + 12.0)
    part1 = min((d(in2, m2) + d(m2, out)) / 0.5 + 10.0, (d(in2, m3) + d(m3, out)) / 0.5 + 12.0)
    assert part0 == pytest.approx((d(in1, m3) + d(m3, out)) / 0.5 + 12.0)
    assert makespan_lower_bound_s(s) == pytest.approx(max(part0, part1))


def test_several_errors_are_all_named(tmp_path: Path) -> None:
    d = paper_data()
    _same_start(d)
    _unoffered_step(d)
    with pytest.raises(ScenarioError) as info:
        parse_scenario(d, source="two.toml")
    text = str(info.value)
    assert "robot R2:" in text and "product micromotor:" in text and text.startswith("invalid scenario two.toml:")


COMMANDS = [["robot", "--id", "R1"], ["machine", "--id", "M1"], ["order", "--id", "O1"], ["plant"]]


@pytest.mark.parametrize("argv", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_every_process_refuses_a_bad_file_at_load(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  argv: list[str]) -> None:
    d = paper_data()
    _move_start("R1", 5.6, 3.0)(d)
    bad = write(tmp_path, d)
    assert cli.main([*argv, "--scenario", str(bad), "--connect", "tcp/127.0.0.1:9"]) == 2
    assert "robot R1: start (5.60, 3.00) is inside machine M2" in capsys.readouterr().err


def test_run_refuses_a_bad_file_at_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = paper_data()
    _same_start(d)
    bad = write(tmp_path, d)
    assert cli.main(["run", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert "robot R2: start (1.10, 2.45) is 0.00 m from robot R1's start" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_check_of_a_malformed_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("width_m = 6.0", "width_m = -6.0"))
    assert cli.main(["scenario", "check", str(bad)]) == 2
    assert "floor.width_m" in capsys.readouterr().err


def test_schema_prints_the_json_schema(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    assert cli.main(["scenario", "schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema == Scenario.model_json_schema()
    assert {"Machine", "Robot", "Order"} <= set(schema["$defs"])


# --- scenario put ---------------------------------------------------------------------------------------------
def _run(coro: Any) -> Any:
    async def bounded() -> Any:
        async with asyncio.timeout(30):
            return await coro

    return asyncio.run(bounded())


def test_put_stores_the_scenario_for_processes_started_by_hand() -> None:
    scen = load_scenario(PAPER)

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, scen.site), net.bus(scen.site) as writer, net.bus(scen.site) as reader:
            version = await cli.put_scenario(writer, scen)
            assert version
            got = await load_scenario_for_process(reader, None, timeout_s=5.0, interval_s=0.02)
            assert got == scen

    _run(main())


def test_put_without_a_blackboard_times_out() -> None:
    scen = load_scenario(PAPER)

    async def main() -> None:
        async with MemoryNetwork().bus(scen.site) as bus:
            with pytest.raises(BusTimeout):
                await cli.put_scenario(bus, scen, deadline_s=0.3)

    _run(main())


def test_put_refuses_a_bad_file_before_joining_the_bus(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = paper_data()
    _unoffered_step(d)
    bad = write(tmp_path, d)
    assert cli.main(["scenario", "put", str(bad), "--connect", "tcp/127.0.0.1:9"]) == 2
    assert "product micromotor: routing step 2 'polish'" in capsys.readouterr().err


def test_checks_do_not_mutate_the_input() -> None:
    d = paper_data()
    before = copy.deepcopy(d)
    parse_scenario(d)
    assert d == before
