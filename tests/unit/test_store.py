from pathlib import Path

import pytest

from blackboard.store import Store
from fabcore.errors import KeyExprError


def ts(t: int, zid: str = "aa") -> str:
    return f"{t}/{zid}"


def test_last_writer_wins_by_timestamp_never_older_over_newer(tmp_path: Path) -> None:
    s = Store(tmp_path / "db.sqlite3")
    assert s.apply_put("k", b"new", ts(200)) == "stored"
    assert s.apply_put("k", b"old", ts(100)) == "stale"
    assert s.get("k") is not None and s.get("k").value == b"new"  # type: ignore[union-attr]
    # Equal times are ordered by the writer's id.
    assert s.apply_put("k", b"same-time-higher-id", ts(200, "bb")) == "stored"


def test_delete_leaves_a_tombstone_so_an_older_put_cannot_resurrect(tmp_path: Path) -> None:
    s = Store(tmp_path / "db.sqlite3")
    s.apply_put("k", b"v", ts(100))
    assert s.apply_delete("k", ts(150)) == "stored"
    assert s.get("k") is None
    assert s.apply_put("k", b"late", ts(120)) == "stale"
    assert s.get("k") is None
    assert s.apply_put("k", b"newer", ts(160)) == "stored"


def test_committed_values_survive_reopen_uncommitted_do_not(tmp_path: Path) -> None:
    db = tmp_path / "db.sqlite3"
    s = Store(db)
    s.apply_put("a", b"1", ts(1))
    s.commit()
    s.apply_put("b", b"2", ts(2))  # never committed
    s._db.close()  # simulate a crash: no final commit
    s2 = Store(db)
    assert s2.get("a") is not None and s2.get("b") is None
    assert s2.apply_put("a", b"0", ts(0)) == "stale"  # timestamps survive too


def test_match_wildcards(tmp_path: Path) -> None:
    s = Store(None)
    for i in range(3):
        s.apply_put(f"fab/d/robot/R{i}/posture", b"{}", ts(i + 1))
    s.apply_put("fab/d/task/T1", b"{}", ts(9))
    assert len(s.match("fab/d/robot/*/posture")) == 3
    assert len(s.match("fab/d/**")) == 4
    assert [k for k, _ in s.match("fab/d/task/T1")] == ["fab/d/task/T1"]


def test_match_refuses_a_malformed_key_expression_with_a_typed_error() -> None:
    s = Store(None)
    s.apply_put("fab/d/task/T1", b"{}", ts(1))
    with pytest.raises(KeyExprError):
        s.match("fab/d/**/**")
    assert s.match("fab/d/@blackboard/*") == []  # a verbatim @ chunk matches only itself


def test_a_memory_store_commits_but_keeps_nothing_after_close() -> None:
    s = Store(None)
    s.apply_put("k", b"v", ts(1))
    s.commit()
    assert not s.dirty and s.get("k") is not None and s.path is None
    s.close()
    assert len(Store(None)) == 0
