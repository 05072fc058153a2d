"""Headless rendering: non-blank frames in both views, colours per id, videos, the render CLI."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from fabcore.errors import PlantError
from fabcore.scenario import Machine, Station, load_scenario
from plant.render import Recorder, Renderer, render_main, render_snapshot
from plant.scene import entity_rgba
from plant.sim import PlantSim

REPO = Path(__file__).resolve().parents[2]
PAPER = REPO / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def sim() -> PlantSim:
    s = PlantSim(load_scenario(PAPER))
    s.attach_pallet("R1")
    s.set_command("R1", 0.3, 0.3)
    s.step_for(1.0)
    return s


def _try_renderer(sim: PlantSim, *, width: int, height: int) -> Renderer:
    try:
        return Renderer(sim, width=width, height=height)
    except PlantError as err:  # pragma: no cover - only on hosts without any off-screen GL
        pytest.skip(f"no off-screen OpenGL here: {err}")


@pytest.mark.parametrize("view", ["top", "perspective"])
def test_rendered_frame_is_not_blank(sim: PlantSim, view: str) -> None:
    with _try_renderer(sim, width=320, height=240) as r:
        frame = r.render(view)  # type: ignore[arg-type]
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.astype(float).var() > 100.0
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50


def test_top_view_shows_each_robot_and_machine_in_its_colour(sim: PlantSim) -> None:
    with _try_renderer(sim, width=600, height=400) as r:
        frame = r.render("top").astype(float)
    colours = entity_rgba(sim.scenario)
    assert len({c for c in colours.values()}) == len(colours)  # distinct per id
    floor = sim.scenario.floor
    scale = 400 / (r.params.top_margin * max(floor.height_m, floor.width_m / 1.5))  # px per metre

    def pixel(x_m: float, y_m: float) -> np.ndarray:
        col = round(300 + (x_m - floor.width_m / 2) * scale)
        row = round(200 - (y_m - floor.height_m / 2) * scale)
        return frame[row - 1 : row + 2, col - 1 : col + 2].reshape(-1, 3).mean(axis=0)

    def nearest_id(rgb: np.ndarray) -> str:
        chroma = rgb / rgb.sum()
        return min(
            colours, key=lambda i: np.linalg.norm(chroma - np.array(colours[i][:3]) / sum(colours[i][:3]))
        )

    # Each machine / station top (just inside its footprint edge) and each robot's chassis rim is nearest,
    # among all entity colours, to its own.
    boxes: list[Machine | Station] = [*sim.scenario.machines, *sim.scenario.stations]
    for box in boxes:
        assert nearest_id(pixel(box.x_m, box.y_max_m - 0.03)) == box.id
    for rid in sim.robot_ids:
        p = sim.posture(rid)
        assert nearest_id(pixel(p.x_m - 0.13, p.y_m)) == rid


def test_snapshot_and_videos(sim: PlantSim, tmp_path: Path) -> None:
    _try_renderer(sim, width=64, height=48).close()
    png = render_snapshot(sim, tmp_path / "snap.png", view="perspective", width=160, height=120)
    img = iio.imread(png)
    assert img.shape == (120, 160, 3) and img.var() > 100.0
    for suffix in ("mp4", "gif"):
        with Recorder(sim, tmp_path / f"run.{suffix}", fps=20, width=160, height=112) as rec:
            for _ in range(10):
                sim.step_for(0.02)
                rec.maybe_capture()
        assert rec.frames == 5  # 0.2 s at 20 fps: frames at 0, 0.05, ..., 0.2 (first at start)
        assert (tmp_path / f"run.{suffix}").stat().st_size > 1000
    frames = iio.imread(tmp_path / "run.gif")
    assert frames.shape[0] == 5
    with pytest.raises(PlantError, match=r"\.mp4 or \.gif"):
        Recorder(sim, tmp_path / "run.avi")
    with pytest.raises(PlantError, match="off-screen buffer"):
        Renderer(sim, width=100000, height=10)


def test_render_cli_writes_snapshots_and_video(tmp_path: Path) -> None:
    out = tmp_path / "out"
    code = render_main(
        [
            str(PAPER),
            "--out",
            str(out),
            "--seconds",
            "1.0",
            "--video",
            "gif",
            "--width",
            "160",
            "--height",
            "120",
            "--fps",
            "10",
        ]
    )
    if code == 1:  # pragma: no cover - only on hosts without any off-screen GL
        pytest.skip("no off-screen OpenGL here")
    assert code == 0
    for name in ("paper_top.png", "paper_perspective.png", "paper.gif"):
        assert (out / name).stat().st_size > 500


def test_render_cli_invalid_scenario_exit_2_names_file_and_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("delta_m = 0.4", "delta_m = -0.4"))
    assert render_main([str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "delta_m" in err
    assert render_main([str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "missing.toml" in capsys.readouterr().err
    assert render_main([str(PAPER), "--out", str(tmp_path / "o"), "--seconds", "-1"]) == 2
    assert render_main([str(PAPER)]) == 2  # --out is required
    assert not (tmp_path / "o").exists()
