"""Streaming sessions: a generated scenario replayed frame by frame equals stateless forecasts of the same window."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from fastapi.testclient import TestClient

from datamodules.av2_extractor import PRESENT_INDEX, load_static_map, map_polylines, read_tracks, scenario_files
from datamodules.vocabulary import AgentType
from serve.app import Settings, create_app
from serve.sessions import SessionNotFound, SessionStore

SESSION_TOLERANCE_M = 1e-3
WINDOW = 40


@pytest.fixture(scope="module")
def client(export_artifacts):
    with TestClient(create_app(export_artifacts, Settings(max_sessions=3, warmup=False), api_key="")) as c:
        yield c


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """One generated AV2-format scenario (agents appear and leave) and its lanes as JSON."""
    from datamodules.generate.av2_format import generate_av2_dataset

    root = tmp_path_factory.mktemp("session_scenario")
    generate_av2_dataset(root, 1, seed=7, num_workers=1, progress=False)
    folder = next(p.parent for p in root.rglob("scenario_*.parquet"))
    parquet, map_json = scenario_files(folder)
    tracks = read_tracks(parquet)
    lines = map_polylines(load_static_map(map_json), tracks.states[0, 0, :2], 1e9, include_lane_boundaries=True)
    lanes = [
        {"centerline": lines.polylines[i].tolist(), "left_boundary": lines.polylines[i + 1].tolist(),
         "right_boundary": lines.polylines[i + 2].tolist()}
        for i in range(0, 3 * len(lines.lane_ids), 3)
    ]
    return tracks, lanes


def type_name(code: int) -> str:
    return AgentType(int(code)).name.lower()


def frame_agents(tracks, k: int) -> list[int]:
    return [i for i in range(len(tracks.track_ids)) if tracks.valid[i, k]]


def window_agents(tracks, k: int) -> list[int]:
    """The agents with a row in the 4 s window ending at frame ``k``: those of frame ``k`` first (the stateless
    route's answer lists only those observed at the present; the others are context, as in the DataModules)."""
    lo = max(0, k - WINDOW + 1)
    present = frame_agents(tracks, k)
    return present + [i for i in range(len(tracks.track_ids)) if tracks.valid[i, lo : k + 1].any() and i not in present]


def stateless_request(tracks, lanes, k: int) -> dict:
    """The same 4 s window as a plain ``POST /v1/forecast``: each agent's rows in it, oldest first, for every agent
    seen in it (one that left before frame ``k`` is context for the others, as a DataModule's scene has it)."""
    agents = []
    for i in window_agents(tracks, k):
        lo = max(0, k - WINDOW + 1)
        # A step the agent was not seen in is a null row (the generator's tracks have dropouts), so that each row
        # keeps its time in the window.
        rows = [state.tolist() if seen else None
                for state, seen in zip(tracks.states[i, lo : k + 1], tracks.valid[i, lo : k + 1])]
        agents.append({"id": str(tracks.track_ids[i]), "type": type_name(tracks.object_type[i]),
                       "is_ego": tracks.track_ids[i] == "AV", "history": rows})
    return {"scenario_id": "stateless", "agents": agents, "lanes": lanes, "horizon_s": 3.0, "num_worlds": 2}


def test_a_replayed_scenario_equals_stateless_forecasts(client, scenario):
    tracks, lanes = scenario
    created = client.post("/v1/sessions", json={"lanes": lanes})
    assert created.status_code == 201, created.text
    session_id = created.json()["session_id"]
    arrivals = departures = context = 0
    previous: set = set()
    for k in range(0, 60):
        present = frame_agents(tracks, k)
        ids = {str(tracks.track_ids[i]) for i in present}
        arrivals += len(ids - previous) if k else 0
        departures += len(previous - ids)
        previous = ids
        frame = {
            "agents": [{"id": str(tracks.track_ids[i]), "type": type_name(tracks.object_type[i]),
                        "is_ego": tracks.track_ids[i] == "AV", "state": tracks.states[i, k].tolist()} for i in present],
            "horizon_s": 3.0, "num_worlds": 2,
        }
        if k % 3 and k < 55:  # every frame is observed; compare a third of them to keep the test short
            assert client.post(f"/v1/sessions/{session_id}/observe", json=frame).status_code == 200
            continue
        streamed = client.post(f"/v1/sessions/{session_id}/observe", json=frame)
        stateless = client.post("/v1/forecast", json=stateless_request(tracks, lanes, k))
        context += len(window_agents(tracks, k)) - len(present)
        assert streamed.status_code == 200 and stateless.status_code == 200, (streamed.text, stateless.text)
        got = np.array([[a["trajectory"] for a in w["agents"]] for w in streamed.json()["worlds"]])
        want = np.array([[a["trajectory"] for a in w["agents"]] for w in stateless.json()["worlds"]])
        assert [a["id"] for a in streamed.json()["worlds"][0]["agents"]] == [str(tracks.track_ids[i]) for i in present]
        assert got.shape == want.shape == (2, len(present), 30, 2)
        assert np.abs(got - want).max() <= SESSION_TOLERANCE_M, f"frame {k}: {np.abs(got - want).max():.2e} m"
        np.testing.assert_allclose([w["probability"] for w in streamed.json()["worlds"]],
                                   [w["probability"] for w in stateless.json()["worlds"]], atol=1e-5)
    assert arrivals > 0 and departures > 0, "the replay should see agents appear and leave"
    assert context > 0, "some compared frame should have agents seen in its window but not in it"
    assert client.delete(f"/v1/sessions/{session_id}").status_code == 204
    gone = client.post(f"/v1/sessions/{session_id}/observe", json=frame)
    assert gone.status_code == 404 and session_id in gone.json()["detail"]


def test_session_limits_and_errors(client):
    # README: an unknown or expired id is a 404 naming it, on a frame and on DELETE alike
    unknown = {"detail": "session 'nope' is unknown or has expired"}
    observed = client.post("/v1/sessions/nope/observe", json={"agents": [{"id": "a", "is_ego": True, "state": [0] * 5}]})
    assert observed.status_code == 404 and observed.json() == unknown, observed.text
    deleted = client.delete("/v1/sessions/nope")
    assert deleted.status_code == 404 and deleted.json() == unknown, deleted.text
    opened = [client.post("/v1/sessions", json={}).json()["session_id"] for _ in range(3 - len(client.app.state.sessions))]
    full = client.post("/v1/sessions", json={})
    assert full.status_code == 503 and full.json()["reason"] == "too_many_sessions" and full.headers["retry-after"]
    scrape = client.get("/metrics").text
    assert "vrd_sessions_open 3.0" in scrape and 'vrd_rejections_total{reason="too_many_sessions"} 1.0' in scrape
    for session_id in opened:
        assert client.delete(f"/v1/sessions/{session_id}").status_code == 204
    session_id = client.post("/v1/sessions", json={}).json()["session_id"]
    no_ego = client.post(f"/v1/sessions/{session_id}/observe", json={"agents": [{"id": "a", "state": [0] * 5}]})
    assert no_ego.status_code == 422 and "is_ego" in no_ego.text
    far = {"agents": [{"id": "a", "is_ego": True, "state": [0] * 5}, {"id": "b", "state": [5000, 0, 0, 0, 0]}]}
    response = client.post(f"/v1/sessions/{session_id}/observe", json=far)
    assert response.status_code == 422 and "agents[1].state" in response.text
    bad_map = client.post("/v1/sessions", json={"av2_map": {"lane_segments": 3}})
    assert bad_map.status_code == 422 and "av2_map" in bad_map.text
    client.delete(f"/v1/sessions/{session_id}")


def test_a_frame_answered_503_still_counts(client, monkeypatch):
    """README: the frame is recorded before the forecast is queued, so a frame answered 503 still counts (the car
    sends the next one, not this one again). A frame turned away at the door (queue full) was not recorded, so the
    next frame's window lost a 10 Hz tick: its rows no longer lined up with the frames sent."""
    from serve.admission import Reason, Rejected

    session_id = client.post("/v1/sessions", json={}).json()["session_id"]

    def frame(x: float) -> dict:
        return {"agents": [{"id": "AV", "is_ego": True, "state": [x, 0.0, 0.0, 8.0, 0.0]}]}

    try:
        assert client.post(f"/v1/sessions/{session_id}/observe", json=frame(0.0)).status_code == 200
        batcher = client.app.state.batcher

        def full():
            raise Rejected(Reason.QUEUE_FULL, "the queue is full")

        with monkeypatch.context() as patch:
            patch.setattr(batcher, "admit", full)
            turned_away = client.post(f"/v1/sessions/{session_id}/observe", json=frame(0.8))
        assert turned_away.status_code == 503 and turned_away.json()["reason"] == "queue_full"
        assert client.post(f"/v1/sessions/{session_id}/observe", json=frame(1.6)).status_code == 200
        frames = client.app.state.sessions.get(session_id).frames
        assert [f.states[0, 0] for f in frames] == [0.0, 0.8, 1.6]
    finally:
        client.delete(f"/v1/sessions/{session_id}")


@pytest.mark.parametrize("av2_map, loc", [
    ({}, ["body", "av2_map", "lane_segments"]),  # no lane_segments: not an AV2 map (av2's from_json requires them)
    ({"drivable_areas": {}}, ["body", "av2_map", "lane_segments"]),
    ({"lane_segments": {"7": {"id": 7, "left_lane_boundary": [{"x": 0, "y": 0}, {"x": 1, "y": 1e300}],
                              "right_lane_boundary": [{"x": 0, "y": 3}]}}},
     ["body", "av2_map", "lane_segments", "7", "left_lane_boundary", 1, "y"]),
    ({"lane_segments": {}, "pedestrian_crossings": {"9": {"id": 9, "edge1": [{"x": 0, "y": 0}],
                                                          "edge2": [{"x": 0, "y": 0}, {"x": 1, "y": 0, "z": 2e7}]}}},
     ["body", "av2_map", "pedestrian_crossings", "9", "edge2", 1, "z"]),
    ({"lane_segments": {"7": {"id": 7, "left_lane_boundary": [{"x": "3", "y": 0}],
                              "right_lane_boundary": [{"x": 0, "y": 3}]}}},
     ["body", "av2_map", "lane_segments", "7", "left_lane_boundary", 0, "x"]),  # once read as 3.0
    ({"lane_segments": {"7": {"id": 7, "left_lane_boundary": [{"x": 0, "y": 0}],
                              "right_lane_boundary": [{"x": 0, "y": 3, "z": True}]}}},
     ["body", "av2_map", "lane_segments", "7", "right_lane_boundary", 0, "z"]),  # once read as 1.0
])
def test_a_bad_av2_map_is_a_422_located_in_the_map(client, av2_map, loc):
    response = client.post("/v1/sessions", json={"av2_map": av2_map})
    assert response.status_code == 422, response.text
    assert [e["loc"] for e in response.json()["detail"]] == [loc]


@pytest.mark.parametrize("av2_map, loc, msg", [
    ({"lane_segments": {"7": {"left_lane_boundary": [], "right_lane_boundary": []}}},
     ["body", "av2_map", "lane_segments", "7"], "has no 'id'"),
    ({"lane_segments": {"7": {"id": 7, "left_lane_boundary": 5, "right_lane_boundary": []}}},
     ["body", "av2_map", "lane_segments", "7", "left_lane_boundary"], "is a number, not a list of points"),
    ({"lane_segments": {}, "pedestrian_crossings": {"9": {"id": 9, "edge1": [{"x": 1, "y": 2}], "edge2": "x"}}},
     ["body", "av2_map", "pedestrian_crossings", "9", "edge2"], "is a string, not a list of points"),
    # Once "not an AV2 map: AttributeError: 'NoneType' object has no attribute 'items'" at body.av2_map.
    ({"lane_segments": {}, "pedestrian_crossings": None},
     ["body", "av2_map", "pedestrian_crossings"], "is null, not an object of entries by id"),
    ({"lane_segments": [{"id": 7}]}, ["body", "av2_map", "lane_segments"], "is a list, not an object of entries by id"),
    # Once a validation error "List should have at least 1 item" without saying which boundary of the lane.
    ({"lane_segments": {"7": {"id": 7, "left_lane_boundary": [{"x": 0, "y": 0}], "right_lane_boundary": []}}},
     ["body", "av2_map", "lane_segments", "7", "right_lane_boundary"], "has no points"),
    ({"lane_segments": {"7": {"id": 7, "left_lane_boundary": [{"x": 0, "y": 0}], "right_lane_boundary": [[0, 1]]}}},
     ["body", "av2_map", "lane_segments", "7", "right_lane_boundary", 0], "is a list, not a point object"),
    ({"lane_segments": {k: {"id": 7, "left_lane_boundary": [{"x": 0, "y": 0}], "right_lane_boundary": [{"x": 0, "y": 1}]}
                        for k in ("7", "8")}},
     ["body", "av2_map", "lane_segments", "8", "id"], "7 is also the id of entry '7'"),
])
def test_an_av2_map_entry_without_its_fields_is_a_422_naming_the_entry(client, av2_map, loc, msg):
    """A lane segment without its ``id``, or a crossing whose edge is not a list of points, is a 422 at that entry of
    the map (its field and point where one is wrong), said without a Python exception's name; it was "not an AV2 map:
    KeyError: 'id'" at ``body.av2_map``, naming no lane among thousands."""
    response = client.post("/v1/sessions", json={"av2_map": av2_map})
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == [{"loc": loc, "msg": msg, "type": "value_error"}]


def test_a_frame_is_parsed_off_the_event_loop(client, monkeypatch):
    """A frame's body is parsed on the featurizing thread: on the event loop, an 8 MB frame of tens of thousands of
    agents (refused only once parsed) held every other request and probe for about a second."""
    import threading

    import serve.app
    from serve.schemas import ObserveRequest

    parse, threads = serve.app._parse, []

    def recording(model, raw):
        if model is ObserveRequest:
            threads.append(threading.current_thread().name)
        return parse(model, raw)

    monkeypatch.setattr(serve.app, "_parse", recording)
    session_id = client.post("/v1/sessions", json={}).json()["session_id"]
    frame = {"agents": [{"id": "AV", "is_ego": True, "state": [0, 0, 0, 8, 0]}], "horizon_s": 0.5}
    assert client.post(f"/v1/sessions/{session_id}/observe", json=frame).status_code == 200
    assert client.post(f"/v1/sessions/{session_id}/observe", content=b"{").status_code == 422
    assert len(threads) == 2 and all(name.startswith("vrd-featurize") for name in threads), threads
    client.delete(f"/v1/sessions/{session_id}")


@pytest.mark.parametrize("raw", [b"\x1f\x8b\x08\x00 gzip", b"[" * 5000, b"{"], ids=["not utf-8", "too deep", "cut"])
def test_a_frame_that_is_not_json_is_a_422_saying_so(client, raw):
    """As on the other JSON routes (FastAPI's own body parsing once answered 400 "There was an error parsing the
    body" to the first two)."""
    session_id = client.post("/v1/sessions", json={}).json()["session_id"]
    response = client.post(f"/v1/sessions/{session_id}/observe", content=raw, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    [issue] = response.json()["detail"]
    assert issue["loc"] == ["body"] and issue["type"] == "json_invalid" and issue["msg"].startswith("Invalid JSON: ")
    client.delete(f"/v1/sessions/{session_id}")


def test_a_session_keeps_its_map_as_arrays(client):
    """A session holds its map's points as float64 arrays, 24 bytes a point: the parsed JSON took about five times
    that (39 MB for a 7.4 MB map), in each of up to max_sessions sessions."""
    line = [[0.5 * i, 0.25 * i] for i in range(1000)]
    body = {"lanes": [{"centerline": line}, {"left_boundary": line, "right_boundary": [[*p, 1.0] for p in line]}],
            "crosswalks": [{"polygon": line[:6]}]}
    session_id = client.post("/v1/sessions", json=body).json()["session_id"]
    kept = client.app.state.sessions.get(session_id).map_source
    arrays = [kept.lanes[0].centerline, kept.lanes[1].left_boundary, kept.lanes[1].right_boundary, *kept.crosswalks[0].edges]
    assert all(isinstance(a, np.ndarray) and a.dtype == np.float64 for a in arrays)
    assert sum(a.nbytes for a in arrays) == 24 * (3 * 1000 + 6)
    np.testing.assert_array_equal(kept.lanes[1].right_boundary, [[*p, 1.0] for p in line])
    assert client.delete(f"/v1/sessions/{session_id}").status_code == 204


def test_a_real_av2_maps_arrays_are_a_fifth_of_its_json(real_av2_dir):
    """README: "A real AV2 map's arrays are about a fifth of its JSON (19 KB of 100 KB)": a session opened with the
    real scenario's ``av2_map`` keeps its lanes' two boundaries and its crossings' two edges, 24 bytes a point."""
    from serve.app import _av2_session_map
    from serve.featurize import MapArrays

    folder = next(path for path in sorted(real_av2_dir.iterdir()) if path.is_dir())
    _, map_path = scenario_files(folder)
    av2_map = json.loads(map_path.read_text())
    points = sum(len(lane[side]) for lane in av2_map["lane_segments"].values()
                 for side in ("left_lane_boundary", "right_lane_boundary"))
    points += sum(len(crossing[edge]) for crossing in av2_map["pedestrian_crossings"].values()
                  for edge in ("edge1", "edge2"))
    kept = MapArrays.of(_av2_session_map(av2_map)).nbytes
    assert kept == 24 * points
    assert 0.15 < kept / map_path.stat().st_size < 0.25 and round(kept / 1000) == 19  # 19 KB of 100 KB


def test_the_default_budget_holds_15_sessions_of_a_body_of_short_numbers(client):
    """docs/serving.md: "a body of short numbers can hold four times its size (32 MiB in an 8 MiB body), so the
    default budget holds 15 of those sessions". A map of the shortest points (``[0,0],``: 6 bytes for 24 as three
    float64) is parsed as the route parses it, in an eighth of the body limit; the whole limit's map, at the same
    bytes per body byte, is opened on a store of the default settings until it is refused for memory."""
    from serve.admission import Reason, Rejected
    from serve.app import _parse
    from serve.featurize import MapArrays
    from serve.schemas import SessionCreate

    defaults, mib = Settings(), 1024 * 1024
    lane = '{"centerline":[' + ",".join(["[0,0]"] * 10_000) + "]}"
    lanes = (defaults.max_body_bytes // 8) // len(lane)
    raw = ('{"lanes":[' + ",".join([lane] * lanes) + "]}").encode()
    ratio = MapArrays.of(_parse(SessionCreate, raw)).nbytes / len(raw)
    assert 3.99 < ratio <= 4.0  # four times its size, less the few bytes around the points
    full_body_map = int(ratio * defaults.max_body_bytes)
    assert round(full_body_map / mib) == 32

    class MapOfTheFullBody:  # what the store counts of a map: its arrays' bytes
        nbytes = full_body_map

    history = client.app.state.runtime.inputs.num_history_steps
    store = SessionStore(defaults.max_sessions, defaults.session_ttl_s, history, defaults.max_agents,
                         max_bytes=defaults.max_session_bytes)
    with pytest.raises(Rejected) as refused:
        for _ in range(defaults.max_sessions):
            store.create(MapOfTheFullBody())
    assert refused.value.reason == Reason.SESSION_MEMORY_FULL and len(store) == 15


def test_sessions_have_a_memory_budget(export_artifacts):
    """Past the budget of the open sessions' bytes (numpy nbytes: their maps, 24 a point of 3 float64, and their
    windows at their most, 57 a row of 40 frames of max_agents agents), opening one more gets 503
    session_memory_full with Retry-After, until one ends; a map over the whole budget is a 422 naming it. The count
    bound alone once let a few sessions of huge maps take unbounded memory."""
    points, max_agents = 1000, 8
    map_bytes, window = 24 * points, WINDOW * max_agents * (5 * 8 + 16 + 1)
    one_map = {"lanes": [{"centerline": [[0.5 * i, 0.0] for i in range(points)]}]}
    budget = int(2.5 * (map_bytes + window))  # two such sessions fit, a third does not
    settings = Settings(max_sessions=10, max_agents=max_agents, max_session_bytes=budget, warmup=False,
                        featurize_processes=0)
    with TestClient(create_app(export_artifacts, settings, api_key="")) as small:
        opened = [small.post("/v1/sessions", json=one_map) for _ in range(2)]
        assert [r.status_code for r in opened] == [201, 201]
        full = small.post("/v1/sessions", json=one_map)
        assert full.status_code == 503 and int(full.headers["retry-after"]) == math.ceil(settings.session_ttl_s)
        assert full.json() == {"reason": "session_memory_full", "detail": (
            f"the open sessions hold {2 * (map_bytes + window)} bytes (their maps and windows); this session's "
            f"{map_bytes + window} more (its map's {map_bytes} and its window's {window}) would pass the budget of "
            f"{budget} bytes; end a session or retry later")}
        assert small.post("/v1/sessions", json={}).status_code == 201  # a session without a map still fits
        assert 'vrd_rejections_total{reason="session_memory_full"} 1.0' in small.get("/metrics").text
        assert small.delete(f"/v1/sessions/{opened[0].json()['session_id']}").status_code == 204
        assert small.post("/v1/sessions", json=one_map).status_code == 201
        huge = {"lanes": [{"centerline": [[0.5 * i, 0.0] for i in range(5 * points)]}]}
        too_big = small.post("/v1/sessions", json=huge)
        assert too_big.status_code == 422 and too_big.json()["detail"] == [{
            "loc": ["body", "lanes"], "type": "value_error",
            "msg": f"the map takes {5 * map_bytes} bytes as arrays, and the session's window up to {window}: more "
                   f"than the {budget} bytes all sessions may hold"}]
        boundary = [{"x": 0.5 * i, "y": 0.0, "z": 0.0} for i in range(2 * points)]
        av2_map = {"lane_segments": {"7": {"id": 7, "left_lane_boundary": boundary, "right_lane_boundary": boundary}}}
        too_big = small.post("/v1/sessions", json={"av2_map": av2_map})
        assert too_big.status_code == 422 and too_big.json()["detail"][0]["loc"] == ["body", "av2_map"], too_big.text
        assert too_big.json()["detail"][0]["msg"].startswith(f"the map takes {2 * 2 * map_bytes} bytes as arrays")
        assert small.get("/v1/model").json()["limits"]["max_session_bytes"] == budget


def test_the_budget_counts_each_sessions_window_at_its_most(export_artifacts):
    """Sessions without a map still hold their windows: 40 frames of up to max_agents agents, 57 bytes a row (5
    float64, a 16-byte id digest and a one-byte type code). The budget counts that from the opening, and a full window holds exactly it;
    once, only the maps were counted, so max_sessions sessions of many agents could pass the budget."""
    from serve.schemas import FrameAgent

    max_agents = 16
    window = WINDOW * max_agents * 57
    settings = Settings(max_sessions=10, max_agents=max_agents, max_session_bytes=2 * window, warmup=False,
                        featurize_processes=0)
    with TestClient(create_app(export_artifacts, settings, api_key="")) as small:
        opened = [small.post("/v1/sessions", json={}) for _ in range(3)]
        assert [r.status_code for r in opened] == [201, 201, 503]
        assert opened[2].json()["detail"].startswith(f"the open sessions hold {2 * window} bytes")
        assert small.get("/metrics").text.count(f"vrd_session_bytes {float(2 * window)}") == 1
        session = small.app.state.sessions.get(opened[0].json()["session_id"])
        for k in range(WINDOW + 5):  # a full window of the most agents, ids of the longest length
            session.record([FrameAgent(id=f"{i:0>128}", is_ego=i == 0, state=[0.1 * k, i, 0, 1, 0])
                            for i in range(max_agents)])
        assert len(session.frames) == WINDOW and sum(f.nbytes for f in session.frames) == window


def test_a_window_is_held_to_the_bound_on_history_rows(client):
    """After a jump of the ego by 2 km, the window holds rows 2 km from its present: a 422 naming the agent, as the
    stateless route answers for that window, until they have left it (once, forecast and served)."""
    session_id = client.post("/v1/sessions", json={}).json()["session_id"]

    def frame(x):
        agents = [{"id": "AV", "is_ego": True, "state": [x, 0, 0, 8, 0]}, {"id": "b", "state": [x - 5, 0, 0, 8, 0]}]
        return {"agents": agents, "horizon_s": 0.5}

    assert [client.post(f"/v1/sessions/{session_id}/observe", json=frame(x)).status_code for x in (0.0, 0.8)] == [200, 200]
    jumped = client.post(f"/v1/sessions/{session_id}/observe", json=frame(2000.0))
    assert jumped.status_code == 422 and jumped.json()["detail"] == [{
        "loc": ["body", "agents", 0, "state"], "type": "value_error",
        "msg": "'AV' 2 frames ago: 2000 m from the ego's present position; at most 1000 m"}]
    answers = [client.post(f"/v1/sessions/{session_id}/observe", json=frame(2000.0 + 0.8 * k)).status_code
               for k in range(1, WINDOW + 1)]
    assert answers == [422] * (WINDOW - 2) + [200, 200]  # until both frames before the jump have left the window
    client.delete(f"/v1/sessions/{session_id}")


def test_a_context_agent_far_from_the_ego_is_a_422_at_the_session(client):
    """A row of an agent absent from this frame (context) held to the same bound: the 422 names it by its id's
    digest (a session keeps no ids) and the frames ago, at the session, since no field of this frame holds it."""
    import hashlib

    session_id = client.post("/v1/sessions", json={}).json()["session_id"]
    url = f"/v1/sessions/{session_id}/observe"
    ego = {"id": "AV", "is_ego": True, "state": [0.0, 0, 0, 8, 0]}
    assert client.post(url, json={"agents": [ego, {"id": "far", "state": [900.0, 0, 0, 0, 0]}]}).status_code == 200
    moved = client.post(url, json={"agents": [{**ego, "state": [-200.0, 0, 0, 8, 0]}], "horizon_s": 0.5})
    digest = hashlib.blake2b(b"far", digest_size=16).hexdigest()
    assert moved.status_code == 422 and moved.json()["detail"] == [{
        "loc": ["path", "session_id"], "type": "value_error",
        "msg": f"an agent absent from this frame (id digest {digest}) 1 frames ago: 1100 m from the ego's present "
               f"position; at most 1000 m"}]
    client.delete(f"/v1/sessions/{session_id}")


def test_sessions_expire_after_their_idle_ttl():
    now = [0.0]
    store = SessionStore(max_sessions=2, ttl_s=10.0, num_history_steps=WINDOW, max_agents=8, clock=lambda: now[0])
    first = store.create(None)
    now[0] = 6.0
    store.get(first.session_id)  # a frame restarts the idle timer
    second = store.create(None)
    now[0] = 15.0
    assert store.get(first.session_id) is first and len(store) == 2
    now[0] = 16.5  # second idle for 10.5 s
    with pytest.raises(SessionNotFound, match=second.session_id):
        store.get(second.session_id)
    assert len(store) == 1


def test_a_window_keeps_the_agents_absent_from_its_newest_frame_as_context():
    """The window of a frame holds, after the frame's agents, every agent seen in it but not in that frame (the most
    recently seen first, with the type of that sighting and its rows), at most max_agents in all: the context a
    stateless request of the same window, and a DataModule's scene, have."""
    import hashlib

    from serve.schemas import FrameAgent

    store = SessionStore(max_sessions=1, ttl_s=10.0, num_history_steps=4, max_agents=3)
    session = store.create(None)

    def frame(*agents):
        return [FrameAgent(id=i, type=kind, is_ego=i == "ego", state=[x, 0.0, 0.0, 1.0, 0.0]) for i, kind, x in agents]

    session.observe(frame(("ego", "vehicle", 0.0), ("a", "cyclist", 5.0), ("b", "vehicle", 9.0)))
    session.observe(frame(("ego", "vehicle", 0.1), ("c", "pedestrian", 3.0)))
    window = session.observe(frame(("ego", "vehicle", 0.2)))
    digest = {i: hashlib.blake2b(i.encode(), digest_size=16).hexdigest() for i in "abc"}
    # c was seen last (one frame ago); a and b two frames ago, a first in its frame; the cap of 3 drops b.
    assert window.track_ids == ["ego", digest["c"], digest["a"]]
    assert [a.type for a in window.agents] == ["vehicle", "pedestrian", "cyclist"]
    assert window.ego_index == 0 and not any(a.is_ego for a in window.agents[1:])
    np.testing.assert_array_equal(window.valid, [[False, True, True, True], [False, False, True, False],
                                                 [False, True, False, False]])
    np.testing.assert_array_equal(window.states[:, :, 0], [[0, 0, 0.1, 0.2], [0, 0, 3, 0], [0, 5, 0, 0]])


def test_a_frame_is_a_tenth_of_a_stateless_request_on_the_real_scene(client, real_av2_dir):
    """The AV2 map JSON opens the session; a frame carries only the agents' present states."""
    folder = next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir())
    parquet, map_json = scenario_files(folder)
    tracks = read_tracks(parquet)
    created = client.post("/v1/sessions", content=json.dumps({"av2_map": json.loads(map_json.read_text())}),
                          headers={"content-type": "application/json"})
    assert created.status_code == 201, created.text
    present = np.flatnonzero(tracks.valid[:, PRESENT_INDEX])
    frame = {"agents": [{"id": str(tracks.track_ids[i]), "type": type_name(tracks.object_type[i]),
                         "is_ego": tracks.track_ids[i] == "AV", "state": tracks.states[i, PRESENT_INDEX].tolist()}
                        for i in present]}
    frame_bytes = len(json.dumps(frame).encode())
    stateless_bytes = parquet.stat().st_size + map_json.stat().st_size  # the body of POST /v1/forecast/av2
    assert frame_bytes <= stateless_bytes / 10, (frame_bytes, stateless_bytes)
    response = client.post(f"/v1/sessions/{created.json()['session_id']}/observe", json=frame)
    assert response.status_code == 200, response.text
    assert len(response.json()["worlds"][0]["agents"]) == len(present)
    client.delete(f"/v1/sessions/{created.json()['session_id']}")


def test_readmes_curl_examples_are_answered(client):
    """README's curl bodies (the stateless forecast, then a session opened on a lane and one frame) as it sends them:
    each is answered 200 or 201 with the worlds and agents it asks for, and the session ends with a 204."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    commands = re.split(r"(?=curl -s localhost:8000)", readme)[1:]  # each curl command up to the next one
    calls = [(re.match(r"curl -s localhost:8000(/\S+)", c)[1], body[1])
             for c in commands if (body := re.search(r"-d '(\{.*?\})'", c, re.S))]
    assert [path for path, _ in calls] == ["/v1/forecast", "/v1/sessions", "/v1/sessions/$S/observe"]
    forecast = client.post("/v1/forecast", json=json.loads(calls[0][1]))
    assert forecast.status_code == 200, forecast.text
    worlds = forecast.json()["worlds"]
    assert len(worlds) == 2 and [len(a["trajectory"]) for a in worlds[0]["agents"]] == [30, 30]  # 3 s at 10 Hz
    opened = client.post("/v1/sessions", json=json.loads(calls[1][1]))
    assert opened.status_code == 201, opened.text
    session = opened.json()["session_id"]
    frame = client.post(f"/v1/sessions/{session}/observe", json=json.loads(calls[2][1]))
    assert frame.status_code == 200, frame.text
    assert [a["id"] for a in frame.json()["worlds"][1]["agents"]] == ["AV", "car1"]
    assert client.delete(f"/v1/sessions/{session}").status_code == 204
