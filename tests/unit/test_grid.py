"""Grid maps: inflation of boxes, docking poses, MovingAI files, timed paths."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents.robot.navigation.grid import (
    DistanceFields,
    GridMap,
    InflationParams,
    TimedPath,
    boxes_from_obstacles,
)
from agents.robot.navigation.movingai import load_map, load_scen, parse_map, parse_scen
from fabcore.errors import GoalBlocked
from fabcore.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
BENCH = Path("/work/shared/bench-data/mapf")


def test_world_cell_round_trip() -> None:
    g = GridMap(np.zeros((4, 6), dtype=bool), resolution_m=0.5, origin_m=(1.0, -1.0))
    assert (g.width, g.height, g.n_cells) == (6, 4, 24)
    assert g.cell_to_world((0, 0)) == pytest.approx((1.25, -0.75))
    for c in [(0, 0), (5, 3), (2, 1)]:
        assert g.world_to_cell(*g.cell_to_world(c)) == c
        assert g.cell_of(g.cell_id(c)) == c
    assert not g.in_bounds(g.world_to_cell(0.9, 0.0))


def test_from_rows_and_adjacency_no_corner_cutting() -> None:
    g = GridMap.from_rows(["..", "@."])
    assert g.is_free((0, 0)) and not g.is_free((0, 1)) and not g.is_free((5, 5))
    adj8 = g.adjacency(8)
    # (0,0) -> (1,1) would cut the corner of the blocked (0,1)
    assert g.cell_id((1, 1)) not in adj8[g.cell_id((0, 0))]
    assert sorted(adj8[g.cell_id((1, 0))]) == sorted([g.cell_id((0, 0)), g.cell_id((1, 1))])
    assert adj8[g.cell_id((0, 1))] == []


def test_boxes_inflated_by_radius_and_margin() -> None:
    p = InflationParams(resolution_m=0.1, robot_radius_m=0.15, margin_m=0.05, block_floor_edges=False)
    g = GridMap.from_boxes([(1.0, 1.0, 1.4, 1.4)], floor_width_m=3.0, floor_height_m=2.0, params=p)
    assert (g.width, g.height) == (30, 20)
    assert not g.is_free(g.world_to_cell(1.2, 1.2))           # inside
    assert not g.is_free(g.world_to_cell(1.55, 1.2))          # 0.15 m beyond the edge: < 0.2
    assert g.is_free(g.world_to_cell(1.65, 1.2))              # 0.25 m beyond
    assert g.is_free(g.world_to_cell(1.55, 1.55))             # diagonal: 0.21 m from the corner
    assert g.is_free(g.world_to_cell(0.05, 0.05))             # edges not blocked here
    p_edges = InflationParams(resolution_m=0.1, robot_radius_m=0.15, margin_m=0.05)
    g2 = GridMap.from_boxes([], floor_width_m=3.0, floor_height_m=2.0, params=p_edges)
    assert not g2.is_free(g2.world_to_cell(0.05, 1.0)) and g2.is_free(g2.world_to_cell(0.25, 1.0))


def test_dock_in_margin_is_cleared_with_a_corridor() -> None:
    p = InflationParams(resolution_m=0.1, robot_radius_m=0.15, margin_m=0.2, block_floor_edges=False)
    # dock 0.25 m from the box: beyond the radius, inside the margin
    box = (1.0, 0.0, 2.0, 2.0)
    dock = (0.75, 1.0)
    plain = GridMap.from_boxes([box], floor_width_m=3.0, floor_height_m=2.0, params=p)
    assert not plain.is_free(plain.world_to_cell(*dock))
    g = GridMap.from_boxes([box], floor_width_m=3.0, floor_height_m=2.0, params=p, docks=[dock])
    c = g.world_to_cell(*dock)
    assert g.is_free(c)
    assert 0 < len(g.cleared_cells) <= 3
    labels = g.components(4)
    assert labels[g.cell_id(c)] == labels[g.cell_id(g.world_to_cell(0.2, 1.0))]


def test_dock_too_close_is_reported() -> None:
    p = InflationParams(resolution_m=0.1, robot_radius_m=0.15, margin_m=0.05)
    with pytest.raises(GoalBlocked, match="dock 1"):
        GridMap.from_boxes([(1.0, 0.0, 2.0, 2.0)], floor_width_m=3.0, floor_height_m=2.0, params=p,
                           docks=[(0.5, 1.0), (1.05, 1.0)])


def test_paper_scenario_docks_and_starts_are_reachable() -> None:
    sc = load_scenario(REPO / "scenarios" / "paper.toml")
    docks = [(m.dock.x_m, m.dock.y_m) for m in sc.machines] + [(s.dock.x_m, s.dock.y_m) for s in sc.stations]
    p = InflationParams(resolution_m=sc.planning.grid_resolution_m,
                        robot_radius_m=sc.robot_body.chassis_radius_m,
                        margin_m=sc.planning.inflation_margin_m)
    g = GridMap.from_boxes(boxes_from_obstacles(sc.obstacles()), floor_width_m=sc.floor.width_m,
                           floor_height_m=sc.floor.height_m, params=p, docks=docks)
    labels = g.components(8)
    places = [g.world_to_cell(x, y) for x, y in docks]
    places += [g.world_to_cell(r.start.x_m, r.start.y_m) for r in sc.robots]
    assert all(g.is_free(c) for c in places)
    assert len({labels[g.cell_id(c)] for c in places}) == 1
    for m in sc.machines:
        assert not g.is_free(g.world_to_cell(m.x_m, m.y_m))


def test_parse_movingai_map_and_scen() -> None:
    text = "type octile\nheight 3\nwidth 4\nmap\n..@.\nG.T.\n....\n"
    g = parse_map(text)
    assert (g.width, g.height) == (4, 3)
    assert not g.is_free((2, 0)) and not g.is_free((2, 1)) and g.is_free((0, 1))
    scen = parse_scen("version 1\n0\tm.map\t4\t3\t0\t0\t3\t2\t5.41421356\n")
    assert scen[0].start == (0, 0) and scen[0].goal == (3, 2)
    assert scen[0].optimal_length == pytest.approx(5.414, 1e-3)
    with pytest.raises(ValueError, match="unknown terrain"):
        parse_map("type octile\nheight 1\nwidth 2\nmap\n.x\n")
    with pytest.raises(ValueError, match="9 fields"):
        parse_scen("version 1\n0 m.map 4 3\n")


@pytest.mark.skipif(not BENCH.is_dir(), reason="shared benchmark data not present")
def test_load_benchmark_files() -> None:
    g = load_map(BENCH / "random-32-32-10.map")
    scen = load_scen(BENCH / "random-32-32-10-random-1.scen")
    assert (g.width, g.height) == (32, 32)
    d = DistanceFields(g, 8)
    for a in scen[:20]:
        assert g.is_free(a.start) and g.is_free(a.goal)
        assert d.steps(a.start, a.goal) >= 0


def test_timed_path_json_waypoints_and_cost() -> None:
    g = GridMap(np.zeros((3, 3), dtype=bool), resolution_m=0.1)
    p = TimedPath(((0, 0), (1, 0), (1, 0), (1, 1), (1, 1), (1, 1)), dt_s=0.5)
    assert p.cost_steps == 3 and p.at(-1) == (0, 0) and p.at(99) == (1, 1)
    back = TimedPath.from_json(json.loads(json.dumps(p.to_json())))
    assert back == p
    wp = p.waypoints(g, t0_s=2.0)
    assert wp[0] == pytest.approx((0.05, 0.05, 2.0)) and wp[3] == pytest.approx((0.15, 0.15, 3.5))
