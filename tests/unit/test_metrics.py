"""Metrics as a typed model: JSON round trip, strictness, and how malformed recorded lines are treated."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from bus.messages import AgentEvent, ContactEvent
from deploy.metrics import Metrics, RunSeries, compute_metrics
from deploy.rundir import EventRecord, RunDir, RunDirError, parse_event_line
from tests.conftest import REPO
from tests.unit.test_report import write_synthetic_run


def metrics_of(run: Path) -> Metrics:
    contents = RunDir(run).read()
    return compute_metrics(contents, RunSeries.from_contents(contents))


def test_metrics_round_trip_through_json(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path)
    m = metrics_of(tmp_path)
    text = m.model_dump_json(indent=2)
    back = Metrics.model_validate_json(text)
    assert back == m
    assert back.constraint_violations.per_robot["R1"].limits.v_max_mps == 0.5
    assert back.orders["O1"].finish_s == 9.5 and back.nmpc_solve_time.overall.n == 6
    assert json.loads(text)["min_separation_m"] == m.min_separation_m  # plain JSON, no NaN


def test_metrics_refuse_unknown_fields_and_are_frozen(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path)
    m = metrics_of(tmp_path)
    data = json.loads(m.model_dump_json())
    data["contacts"]["surprise"] = 1
    with pytest.raises(ValidationError, match="surprise"):
        Metrics.model_validate(data)
    with pytest.raises(ValidationError):
        m.ok = False


def test_an_empty_run_still_has_valid_metrics(tmp_path: Path) -> None:
    m = metrics_of(tmp_path)
    assert Metrics.model_validate_json(m.model_dump_json()) == m
    assert not m.ok and m.makespan_s is None and m.nmpc_solve_time.overall.p50_ms is None
    assert "events.jsonl" in m.missing


GOOD = EventRecord(wall_s=1.0, key="fab/demo/events/plant",
                   event=ContactEvent(a="R1", b="R2", t_s=2.0, x_m=1.0, y_m=1.0)).model_dump_json()


def test_parse_event_line_names_the_line() -> None:
    path = Path("/run/events.jsonl")
    rec = parse_event_line(GOOD, line_no=1, path=path)
    assert isinstance(rec.event, ContactEvent) and rec.event.b == "R2"
    with pytest.raises(RunDirError, match=r"events.jsonl line 7: not JSON") as info:
        parse_event_line("{oops", line_no=7, path=path)
    assert info.value.line == 7 and info.value.path == path
    unknown = json.dumps({"wall_s": 1.0, "key": "k", "event": {"kind": "teleport", "t_s": 1.0}})
    with pytest.raises(RunDirError, match=r"line 3: EventRecord\.event"):
        parse_event_line(unknown, line_no=3, path=path)


def test_malformed_event_lines_are_counted_and_skipped_with_their_line_numbers(tmp_path: Path) -> None:
    """As the report always did (a run's report must come out whatever the recorder left), but the
    note now says which lines and why."""
    agent = json.dumps({"wall_s": 2.0, "key": "fab/demo/events/O1",
                        "event": AgentEvent(source="O1", t_s=1.0, what="auction",
                                            detail={"wall_ms": 3.0, "bids": 2}).model_dump(mode="json")})
    no_wall = json.dumps({"key": "k", "event": json.loads(GOOD)["event"]})
    lines = [GOOD, "not json", "", agent, no_wall, json.dumps([1, 2]), '{"wall_s": 1, "key": "k", "event": {}}']
    RunDir(tmp_path).events.write_text("\n".join(lines) + "\n")
    contents = RunDir(tmp_path).read()
    assert [type(e.event) for e in contents.events] == [ContactEvent, AgentEvent]
    assert contents.malformed_event_lines == 4
    note = next(n for n in contents.notes if n.startswith("events.jsonl"))
    assert note.startswith("events.jsonl: 4 malformed lines skipped")
    for line_no in (2, 5, 6, 7):
        assert f"line {line_no}:" in note, note
    assert "line 3:" not in note  # a blank line is not an error
    m = compute_metrics(contents, RunSeries.from_contents(contents))
    assert m.events.malformed_lines == 4 and note in m.notes
    assert m.contacts.count == 1 and m.auctions.wall_time.n == 1


def test_malformed_csv_rows_and_task_entries_are_counted_and_skipped(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path)
    rd = RunDir(tmp_path)
    with rd.postures.open("a") as fh:
        fh.write("1.0,R1,nan,2.0,0,0,0,0\n0.5,R1,oops,2.0,0,0,0,0\n0.5,R1\n")
    tasks = json.loads(rd.tasks.read_text())
    tasks.append({"task_id": "T9", "kind": "teleport"})
    rd.tasks.write_text(json.dumps(tasks))
    contents = rd.read()
    assert len(contents.postures) == 101 + 81 and len(contents.tasks) == 6
    assert any(n.startswith("postures.csv: 3 malformed rows skipped") for n in contents.notes), contents.notes
    assert any(n.startswith("tasks.json: 1 malformed entries skipped (entry 6: TaskRecord.") for n in contents.notes)


def test_the_report_modules_do_not_import_matplotlib_until_drawing() -> None:
    code = ("import sys, deploy.report, deploy.metrics, deploy.rundir, deploy.plots\n"
            "print('matplotlib' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
