from pathlib import Path

import pytest

from fabcore.errors import ScenarioError
from fabcore.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]


def test_paper_scenario_loads() -> None:
    s = load_scenario(REPO / "scenarios" / "paper.toml")
    assert [m.id for m in s.machines] == ["M1", "M2", "M3"]
    assert [r.id for r in s.robots] == ["R1", "R2"]
    assert s.delta_m == pytest.approx(0.4)
    assert 2 * s.robot_body.chassis_radius_m < s.delta_m


def test_wrong_field_names_the_file_and_the_field(tmp_path: Path) -> None:
    text = (REPO / "scenarios" / "paper.toml").read_text().replace("width_m = 6.0", "width_m = -6.0")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(bad)
    assert str(bad) in str(info.value) and "floor.width_m" in str(info.value)


def test_unknown_field_and_bad_toml(tmp_path: Path) -> None:
    text = (REPO / "scenarios" / "paper.toml").read_text().replace("[floor]", "[floor]\ncolour = 'red'")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ScenarioError, match=r"floor\.colour"):
        load_scenario(bad)
    bad.write_text("this is = = not toml")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")


def test_cross_references_are_checked(tmp_path: Path) -> None:
    text = (REPO / "scenarios" / "paper.toml").read_text()
    text = text.replace('product = "micromotor"', 'product = "pump"')
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ScenarioError, match="not a known product"):
        load_scenario(bad)
