"""The SUMO engine behind the generators: the scenario library, the in-memory map and recording, and its errors.

References are independent of the code under test: the ``.net.xml`` parsed with ``xml.etree`` for the lane graph,
finite differences of SUMO's positions for its angles and speeds, and av2's own map loader.
"""

from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from datamodules.generate import av2_format, networks, sumo_engine
from datamodules.generate.networks import NetworkKind, build_network
from datamodules.generate.recording import AgentClass, read_road_map
from datamodules.generate.simulation import draw_network, run_sumo


@pytest.fixture(scope="module")
def junction_run():
    """A short run (30 s at 10 Hz) on a signalised 4-way junction."""
    return run_sumo(draw_network(NetworkKind.FOUR_WAY_SIGNALISED, 5), 6, end_s=30.0, step_s=0.1)


@pytest.mark.parametrize("kind", list(NetworkKind))
def test_every_library_kind_builds_and_has_traffic(kind, tmp_path):
    spec = draw_network(kind, 3)
    road_map = read_road_map(build_network(spec, tmp_path))
    lanes = road_map.lanes
    assert len(lanes) >= 5
    for lane in lanes.values():
        assert set(lane.successors) <= set(lanes) and set(lane.predecessors) <= set(lanes)
        assert lane.centerline.shape[1] == 2 and lane.width > 1.0
    assert any(lane.is_intersection for lane in lanes.values())  # every kind has a junction or a merge
    assert bool(road_map.crossings) == (kind in networks.URBAN_KINDS)
    # Geometry is jittered by the seed, and the same seed gives the same network.
    other = draw_network(kind, 4)
    assert [n[1:3] for n in spec.nodes] != [n[1:3] for n in other.nodes]
    again = tmp_path / "again"
    again.mkdir()
    files = networks.write_plain_xml(draw_network(kind, 3), again)
    assert [f.read_bytes() for f in files] == [(tmp_path / f.name).read_bytes() for f in files]
    run = run_sumo(spec, 1, end_s=40.0, step_s=0.2)
    classes = set(run.recording.agent_classes)
    assert AgentClass.CAR in classes
    if kind in networks.URBAN_KINDS:
        assert AgentClass.PEDESTRIAN in classes


def test_lane_graph_matches_sumo_connections(tmp_path):
    net_file = build_network(draw_network(NetworkKind.ROUNDABOUT, 2), tmp_path)
    road_map = read_road_map(net_file)
    expected: dict[str, set[str]] = {}
    for c in ET.parse(net_file).getroot().iter("connection"):
        source = f"{c.get('from')}_{c.get('fromLane')}"
        target = c.get("via") or f"{c.get('to')}_{c.get('toLane')}"
        if source in road_map.lanes and target in road_map.lanes:
            expected.setdefault(source, set()).add(target)
    assert expected
    for lane_id, lane in road_map.lanes.items():
        assert set(lane.successors) == expected.get(lane_id, set()), lane_id
        for successor in lane.successors:
            assert lane_id in road_map.lanes[successor].predecessors
    # Internal lanes are exactly SUMO's junction lanes (ids starting with ':').
    assert all(lane.is_intersection == lane_id.startswith(":") for lane_id, lane in road_map.lanes.items())


def test_recording_states_agree_with_positions(junction_run):
    rec = junction_run.recording
    assert rec.positions.shape == (len(rec.agent_ids), rec.num_steps, 2) and len(set(rec.agent_ids)) == len(rec.agent_ids)
    checked = 0
    for i, agent_class in enumerate(rec.agent_classes):
        steps = np.flatnonzero(rec.valid[i])
        assert np.all(np.diff(steps) == 1)  # one contiguous life
        if agent_class != AgentClass.CAR or len(steps) < 20:
            continue
        xy = rec.positions[i, steps]
        step_vectors = np.diff(xy, axis=0) / rec.step_s
        step_speed = np.linalg.norm(step_vectors, axis=1)
        moving = step_speed > 3.0
        # Heading (from SUMO's angle) points along the displacement (from SUMO's positions).
        direction = np.arctan2(step_vectors[moving, 1], step_vectors[moving, 0])
        heading = rec.headings[i, steps[1:]][moving]
        assert np.abs((direction - heading + np.pi) % (2 * np.pi) - np.pi).max() < 0.2
        np.testing.assert_allclose(step_speed[moving], rec.speeds[i, steps[1:]][moving], rtol=0.1, atol=0.3)
        checked += int(moving.sum())
    assert checked > 100


def test_runs_are_deterministic_and_prefixes():
    spec = draw_network(NetworkKind.T_SIGNALISED, 8)
    long = run_sumo(spec, 9, end_s=30.0, step_s=0.1, demand_end_s=60.0).recording
    short = run_sumo(spec, 9, end_s=20.0, step_s=0.1, demand_end_s=60.0).recording
    # A shorter run is an exact prefix of a longer one with the same demand.
    cut = long.window(0, short.num_steps)
    assert cut.agent_ids == short.agent_ids
    np.testing.assert_array_equal(cut.positions, short.positions)
    other = run_sumo(spec, 10, end_s=20.0, step_s=0.1, demand_end_s=60.0).recording
    assert other.agent_ids != short.agent_ids or not np.array_equal(other.positions, short.positions)


def test_netconvert_failure_names_the_command_and_quotes_sumo(tmp_path):
    spec = draw_network(NetworkKind.MERGE, 1)
    spec.edges[0]["start"] = "no_such_node"
    with pytest.raises(sumo_engine.SumoError) as caught:
        build_network(spec, tmp_path)
    message = str(caught.value)
    assert "netconvert" in message and "no_such_node" in message and "SUMO said:" in message


def test_missing_binary_fails_clearly_and_writes_no_scenario(tmp_path, monkeypatch):
    monkeypatch.setattr(sumo_engine, "sumo_home", lambda: tmp_path / "no-sumo")
    out = tmp_path / "out"
    with pytest.raises(sumo_engine.SumoError, match="netconvert.*missing"):
        av2_format.generate_av2_dataset(out, 2, 0, num_workers=1, progress=False)
    assert not [p for p in out.rglob("*") if p.is_file()]


def test_sumo_error_in_a_run_leaves_no_half_written_scenario(tmp_path, failing_sumo):
    with pytest.raises(sumo_engine.SumoError) as caught:
        av2_format.generate_av2_dataset(tmp_path / "out", 2, 0, num_workers=1, progress=False)
    assert "sumo" in str(caught.value) and "SUMO said:" in str(caught.value)
    assert not list((tmp_path / "out").rglob("*.parquet")) and not list((tmp_path / "out").rglob("*.json"))


def test_av2_map_of_every_kind_loads_with_av2(tmp_path):
    from av2.map.map_api import ArgoverseStaticMap

    # The kinds the AV2 generator draws (the straight highway is highD's only).
    for k, kind in enumerate(dict.fromkeys(av2_format.RUN_KINDS)):
        with tempfile.TemporaryDirectory() as tmp:
            road_map = read_road_map(build_network(draw_network(kind, 11), Path(tmp)))
        frame = av2_format._CityFrame(np.random.default_rng(k))
        run_map = av2_format._run_map(road_map, frame, first_id=1000)
        some_lane = next(iter(run_map.lane_points.values()))
        map_json = av2_format._scene_map(run_map, np.repeat(some_lane[:1], 110, axis=0))
        path = tmp_path / f"log_map_archive_{kind.value}.json"
        path.write_text(av2_format.map_json_text(map_json))
        static_map = ArgoverseStaticMap.from_json(path)
        ids = set(static_map.vector_lane_segments)
        assert ids and all(set(s.successors) <= ids for s in static_map.vector_lane_segments.values())
        lengths = [
            np.linalg.norm(np.diff(static_map.get_lane_segment_centerline(i)[:, :2], axis=0), axis=1).sum() for i in ids
        ]
        assert max(lengths) <= av2_format.LANE_SEGMENT_M + 1.0  # SUMO lanes are cut into AV2-sized segments
        assert bool(static_map.vector_pedestrian_crossings) == (kind in networks.URBAN_KINDS)
