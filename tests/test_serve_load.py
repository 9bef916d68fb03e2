"""Serving under load: batching gives the same answers, admission answers 503 + Retry-After, probes, metrics, the API
key, non-finite forecasts, the documented statuses, and a graceful SIGTERM of a real uvicorn (input bounds are in
``test_serve.py``'s bad requests)."""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from datamodules.scene import pad_scenes
from model_fixtures import straight_road_scene
from serve.admission import Reason, Rejected
from serve.app import Settings, create_app
from serve.auth import load_api_key
from serve.batching import Batcher, BatchSettings, ForecastJob, forecast_batch
from serve.runtime import Runtime, encoder_inputs
from server_process import start_server
from test_serve import make_request

BATCH_TOLERANCE_M = 1e-4


@pytest.fixture(scope="module")
def runtime(export_artifacts):
    return Runtime(export_artifacts)


@pytest.fixture(scope="module")
def client(export_artifacts):
    with TestClient(create_app(export_artifacts, api_key="")) as c:
        yield c


def mixed_jobs():
    """Scenes of different agent and polyline counts, worlds, horizons, with and without an ego plan."""
    plan = np.stack([np.arange(1, 31) * 0.8, np.zeros(30)], axis=1)
    return [
        ForecastJob(straight_road_scene(5, 3, seed=0), 3, 60),
        ForecastJob(straight_road_scene(9, 1, seed=1), 1, 23, plan),
        ForecastJob(straight_road_scene(3, 2, seed=2), 6, 7),
        ForecastJob(straight_road_scene(6, 3, seed=3), 2, 60, plan[:10]),
    ]


def alone(runtime, job):
    """The same request through :meth:`Runtime.forecast`, a batch of one (the unbatched code path)."""
    plan = None if job.ego_plan is None else job.ego_plan[None].astype(np.float32)
    out = runtime.forecast(encoder_inputs(pad_scenes([job.scene])), job.num_worlds, plan, job.horizon_steps)
    return out.trajectories[0], out.probabilities[0]


def test_a_batched_answer_equals_the_request_served_alone(runtime):
    jobs = mixed_jobs()
    results, _ = forecast_batch(runtime, jobs)
    for job, result in zip(jobs, results):
        expected, expected_p = alone(runtime, job)
        assert result.trajectories.shape == expected.shape
        assert np.abs(result.trajectories - expected).max() <= BATCH_TOLERANCE_M
        np.testing.assert_allclose(result.probabilities, expected_p, atol=1e-6)


def test_the_worker_batches_concurrent_requests(runtime):
    batches = []
    batcher = Batcher(runtime, BatchSettings(max_batch_size=8, max_batch_wait_ms=300, max_queue=8,
                                             queue_timeout_ms=10_000), on_batch=lambda size, stages: batches.append(size))
    jobs = mixed_jobs()
    futures = [batcher.submit(job) for job in jobs]  # queued before the worker starts: one batch
    batcher.start()
    results = [f.result(timeout=60) for f in futures]
    assert batcher.close(10)
    assert batches == [len(jobs)]
    for job, result in zip(jobs, results):
        assert result.timing_ms["batch_size"] == len(jobs) and result.timing_ms["queue"] >= 0
        assert np.abs(result.trajectories - alone(runtime, job)[0]).max() <= BATCH_TOLERANCE_M


def test_a_lone_request_does_not_wait_out_the_batching_window(runtime):
    # With no other request admitted, none can join the batch: the worker starts at once, not after the window.
    batcher = Batcher(runtime, BatchSettings(max_batch_size=8, max_batch_wait_ms=5_000, max_queue=8,
                                             queue_timeout_ms=60_000))
    batcher.start()
    job = mixed_jobs()[0]
    result = batcher.submit(job).result(timeout=60)
    assert batcher.close(10)
    assert result.timing_ms["batch_size"] == 1 and result.timing_ms["queue"] < 1_000
    assert np.abs(result.trajectories - alone(runtime, job)[0]).max() <= BATCH_TOLERANCE_M


class SlowRuntime:
    """A runtime whose encoder waits for ``release``: the queue fills while the worker is busy."""

    def __init__(self, runtime):
        self.runtime = runtime
        self.release = threading.Event()

    def __getattr__(self, name):
        return getattr(self.runtime, name)

    def encode(self, feeds):
        self.release.wait(30)
        return self.runtime.encode(feeds)


def test_admission_rejects_past_the_queue_and_its_timeout(runtime):
    """``max_queue`` bounds the requests in flight, the one the worker runs included (as Ray Serve's
    ``max_ongoing_requests``): with 3, one running and two waiting fill it. Once, the running one's place was given
    back when the worker took it, so a 64-client load kept the bound's requests waiting besides the batch being run."""
    slow = SlowRuntime(runtime)
    reasons = []
    batcher = Batcher(slow, BatchSettings(max_batch_size=1, max_batch_wait_ms=0, max_queue=3, queue_timeout_ms=200),
                      on_reject=reasons.append)
    batcher.start()
    busy = batcher.submit(mixed_jobs()[0])  # the worker takes it and blocks in encode
    time.sleep(0.2)
    assert (batcher.in_flight, batcher.queue_depth) == (1, 0)  # running: in flight, not queued
    waiting = [batcher.submit(job) for job in mixed_jobs()[:2]]
    assert (batcher.in_flight, batcher.queue_depth) == (3, 2)
    with pytest.raises(Rejected) as full:
        batcher.submit(mixed_jobs()[2])
    assert full.value.reason is Reason.QUEUE_FULL and full.value.retry_after_s > 0
    assert "3 requests in flight" in full.value.message
    time.sleep(0.3)  # the waiting ones pass their 200 ms before work begins
    slow.release.set()
    assert busy.result(30).trajectories.shape == (3, 5, 60, 2)  # admitted and begun: finished
    for future in waiting:
        with pytest.raises(Rejected) as late:
            future.result(30)
        assert late.value.reason is Reason.QUEUE_TIMEOUT and "before work began" in late.value.message
    assert (batcher.in_flight, batcher.queue_depth) == (0, 0)  # every place given back, answered or refused
    assert batcher.close(10)
    with pytest.raises(Rejected) as closed:
        batcher.submit(mixed_jobs()[0])
    assert closed.value.reason is Reason.SHUTTING_DOWN
    assert reasons == [Reason.QUEUE_FULL, Reason.QUEUE_TIMEOUT, Reason.QUEUE_TIMEOUT, Reason.SHUTTING_DOWN]


class TimedRuntime:
    """A runtime whose encoder takes ``seconds``: the worker's measured time per request is known."""

    def __init__(self, runtime, seconds):
        self.runtime, self.seconds = runtime, seconds

    def __getattr__(self, name):
        return getattr(self.runtime, name)

    def encode(self, feeds):
        time.sleep(self.seconds)
        return self.runtime.encode(feeds)


def test_the_door_turns_away_a_request_that_would_wait_past_its_timeout(runtime):
    """After batches of ~0.3 s each, 2 requests ahead mean ~0.6 s of wait: past a 0.5 s timeout, a 503 at admission."""
    reasons = []
    batcher = Batcher(TimedRuntime(runtime, 0.3), BatchSettings(max_batch_size=1, max_batch_wait_ms=0, max_queue=8,
                                                                queue_timeout_ms=500), on_reject=reasons.append)
    batcher.start()
    for _ in range(4):  # the running mean of the worker's time per request: ~0.3 s
        batcher.submit(mixed_jobs()[2]).result(30)
    first, second = batcher.admit(), batcher.admit()  # 1 ahead: ~0.3 s; 2 ahead: ~0.6 s > 0.5 s
    with pytest.raises(Rejected) as turned_away:
        batcher.admit()
    assert turned_away.value.reason is Reason.QUEUE_TIMEOUT and "more than the queue timeout" in turned_away.value.message
    first.release()
    second.release()
    batcher.admit().release()  # an empty queue admits again at once
    assert reasons == [Reason.QUEUE_TIMEOUT]
    # A request already past its timeout before featurizing is turned away before any work on it.
    with pytest.raises(Rejected) as late:
        batcher.check_deadline(time.monotonic() - 0.6)
    assert late.value.reason is Reason.QUEUE_TIMEOUT and "before work began" in late.value.message
    batcher.check_deadline(time.monotonic())  # on time: no error
    assert batcher.close(10)


def asgi_post(app, path: str, content_type: bytes, body: bytes, stall_after: int | None = None):
    """POST ``body`` to ``path`` at the ASGI level (a test client sends whole bodies): (status, JSON body, seconds).
    With ``stall_after``, the client sends the headers (the whole body's Content-Length) and that many bytes, then
    stalls: the rest never comes."""
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"content-type", content_type), (b"content-length", str(len(body)).encode())],
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}
    sent, messages = [], []

    async def receive():
        sent.append(1)
        if len(sent) == 1:
            first = body if stall_after is None else body[:stall_after]
            return {"type": "http.request", "body": first, "more_body": stall_after is not None}
        await asyncio.Event().wait()  # a stalled client, or one whose whole body was read: nothing more comes

    async def send(message):
        messages.append(message)

    async def post():
        started = time.monotonic()
        await asyncio.wait_for(app(scope, receive, send), 5)
        return time.monotonic() - started

    seconds = asyncio.run(post())
    status = next(m["status"] for m in messages if m["type"] == "http.response.start")
    return status, json.loads(b"".join(m.get("body", b"") for m in messages)), seconds


async def stalled(body: bytes):
    """A request body that sends the first 10 bytes of ``body`` and then nothing more."""
    yield body[:10]
    await asyncio.Event().wait()  # the rest never comes


def test_a_stalled_body_holds_an_upload_place_for_the_body_timeout_and_no_place_in_the_queue(export_artifacts):
    """A client that sends a few bytes and stalls gets a 408 (``Connection: close``) once the body timeout has
    passed, and gives its upload place back; meanwhile it holds no place in the queue (``max_queue`` 1 serves an
    honest request beside it), and uploads past ``max_uploads`` get 503 ``too_many_uploads`` at once. Once, eight
    stalled connections held the whole queue, and every other request got 503 ``queue_full``."""
    settings = Settings(warmup=False, featurize_processes=0, max_queue=1, max_uploads=2, body_timeout_s=0.5)
    app = create_app(export_artifacts, settings, api_key="")
    body = json.dumps(make_request(num_agents=2, horizon_s=1.0)).encode()
    json_type = {"content-type": "application/json"}

    async def run():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test", timeout=10) as http:
            started = time.monotonic()
            first = asyncio.create_task(http.post("/v1/forecast", content=stalled(body), headers=json_type))
            await asyncio.sleep(0.05)
            beside = await http.post("/v1/forecast", content=body, headers=json_type)
            second = asyncio.create_task(http.post("/v1/forecast", content=stalled(body), headers=json_type))
            await asyncio.sleep(0.05)
            turned_away = await http.post("/v1/forecast", content=body, headers=json_type)
            timed_out = await asyncio.gather(first, second)
            seconds = time.monotonic() - started
            after = await http.post("/v1/forecast", content=body, headers=json_type)
            scrape = (await http.get("/metrics")).text
        return beside, turned_away, timed_out, seconds, after, scrape

    with TestClient(app):  # the app's lifespan
        beside, turned_away, timed_out, seconds, after, scrape = asyncio.run(run())
    assert beside.status_code == 200, beside.text
    assert turned_away.status_code == 503 and turned_away.json()["reason"] == "too_many_uploads", turned_away.text
    assert int(turned_away.headers["retry-after"]) >= 1
    for response in timed_out:
        assert response.status_code == 408 and response.json()["reason"] == "body_timeout", response.text
        assert "body timeout of 0.5 s" in response.json()["detail"] and response.headers["connection"] == "close"
    assert 0.5 <= seconds < 3, seconds
    assert after.status_code == 200, after.text  # the upload places were given back
    assert sample(scrape, "vrd_rejections_total", reason="too_many_uploads") == 1
    assert sample(scrape, "vrd_requests_total", route="/v1/forecast", status="408") == 2
    assert app.state.batcher.queue_depth == 0 and len(app.state.uploads) == 0


def test_the_bodies_in_flight_are_held_to_a_byte_budget(export_artifacts):
    """The bodies of all requests in flight hold at most ``max_body_bytes_in_flight`` bytes together: a request whose
    Content-Length (or a chunked body's first bytes) would pass it gets 503 ``upload_memory_full`` with Retry-After
    and ``Connection: close`` at once, counted by reason; its bytes are given back once a request ends. Before, the
    per-upload bounds let 32 uploads of 8 MiB and the queue's bodies (about 384 MiB) be held at once. A request
    that never reads its body (a frame to an unknown session, answered from its path) costs nothing."""
    budget, declared = 300_000, 150_000
    settings = Settings(warmup=False, featurize_processes=0, max_body_bytes=200_000,
                        max_body_bytes_in_flight=budget, body_timeout_s=0.5)
    app = create_app(export_artifacts, settings, api_key="")
    body = json.dumps(make_request(num_agents=2, horizon_s=1.0)).encode()
    json_type = {"content-type": "application/json"}

    async def chunked():
        yield body[:1000]
        yield body[1000:]

    async def run():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test", timeout=10) as http:
            declaring = {**json_type, "content-length": str(declared)}
            holders = [asyncio.create_task(http.post("/v1/forecast", content=stalled(body), headers=declaring))
                       for _ in range(2)]
            await asyncio.sleep(0.1)
            held = app.state.body_budget.nbytes
            over = await http.post("/v1/forecast", content=body, headers=json_type)
            over_chunked = await http.post("/v1/forecast", content=chunked(), headers=json_type)
            from_path = await http.post("/v1/sessions/unknown/observe", content=stalled(body), headers=declaring)
            timed_out = await asyncio.gather(*holders)
            after = await http.post("/v1/forecast", content=body, headers=json_type)
            scrape = (await http.get("/metrics")).text
        return held, over, over_chunked, from_path, timed_out, after, scrape

    with TestClient(app):  # the app's lifespan
        held, over, over_chunked, from_path, timed_out, after, scrape = asyncio.run(run())
    assert held == 2 * declared  # each stalled body's whole Content-Length, not the 10 bytes that came
    assert over.status_code == 503 and over.json() == {
        "reason": "upload_memory_full", "detail": f"the request bodies in flight hold {held} bytes; this one's "
                                                  f"{len(body)} more would pass the server's budget of {budget} bytes "
                                                  "for them"}, over.text
    assert over.headers["retry-after"] == "1" and over.headers["connection"] == "close"
    assert over_chunked.status_code == 503 and "this one's 1000 more" in over_chunked.json()["detail"]
    assert from_path.status_code == 404, from_path.text
    assert [r.status_code for r in timed_out] == [408, 408]
    assert after.status_code == 200, after.text  # the stalled bodies' bytes were given back
    assert sample(scrape, "vrd_rejections_total", reason="upload_memory_full") == 2
    assert sample(scrape, "vrd_body_bytes_in_flight") == 0 and app.state.body_budget.nbytes == 0


def test_the_body_budget_must_hold_one_body_of_the_size_limit():
    """A budget under the body size limit would refuse every body of the limit's size: refused when set. The default
    (0) is 64 MiB, or the body limit if larger, so that raising ``--max-body-bytes`` alone never refuses to start."""
    from serve.app import SettingError

    with pytest.raises(SettingError, match=r"^max_body_bytes_in_flight is 999; it must be 0 \(the default budget\) "
                                           r"or at least max_body_bytes \(1000\): a body of the size limit must fit$"):
        Settings(max_body_bytes=1000, max_body_bytes_in_flight=999)
    assert Settings(max_body_bytes=1000, max_body_bytes_in_flight=1000).body_bytes_budget == 1000
    assert Settings().body_bytes_budget == 64 * 2**20
    assert Settings.from_env({"VRD_MAX_BODY_BYTES": str(100 * 2**20)}).body_bytes_budget == 100 * 2**20
    with pytest.raises(ValueError, match=r"^\$VRD_MAX_BODY_BYTES_IN_FLIGHT is '10'; it must be 0 \(the default"):
        Settings.from_env({"VRD_MAX_BODY_BYTES_IN_FLIGHT": "10"})


def test_readmes_body_budget_figures(monkeypatch):
    """README's table: the default budget holds 8 bodies of the 8 MiB limit, or about 340 of a 64-agent request's
    199 KB (``benchmarks/bench_http.py``'s request, as the load runs send it)."""
    import sys
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    monkeypatch.delitem(sys.modules, "bench_http", raising=False)
    from bench_http import request_body

    request = len(json.dumps(request_body(64)).encode())
    budget = Settings().body_bytes_budget
    assert round(request / 1000) == 199 and budget // Settings().max_body_bytes == 8
    assert round(budget / request, -1) == 340


class _Lines(logging.Handler):
    """The service's log lines, parsed."""

    def __init__(self):
        super().__init__()
        self.events = []

    def emit(self, record):
        self.events.append(json.loads(record.getMessage()))


@pytest.mark.parametrize("given, budget", [(0, 64 * 2**20), (9 * 2**20, 9 * 2**20)], ids=["default", "set"])
def test_the_startup_line_logs_the_settings_in_effect(export_artifacts, given, budget):
    """The start-up line's ``max_body_bytes_in_flight`` is the budget the bodies are held to: with the default (0)
    it said 0, a budget of nothing, while the server held them to 64 MiB."""
    lines, serve_log = _Lines(), logging.getLogger("serve")
    serve_log.addHandler(lines)
    try:
        app = create_app(export_artifacts, Settings(warmup=False, featurize_processes=0, max_body_bytes_in_flight=given),
                         api_key="")
    finally:
        serve_log.removeHandler(lines)
    startup = next(e for e in lines.events if e.get("event") == "startup")
    assert startup["settings"]["max_body_bytes_in_flight"] == budget == app.state.body_budget.limit
    assert startup["settings"]["max_body_bytes"] == 8 * 2**20 and startup["settings"]["featurize_processes"] == 0
    with TestClient(app):  # its lifespan's shutdown stops the batch worker
        pass


_MULTIPART = b"multipart/form-data; boundary=b0undary"
_UPLOAD = (b'--b0undary\r\nContent-Disposition: form-data; name="scenario"; filename="scenario_x.parquet"\r\n\r\n'
           + b"PAR1" * 25_000)


@pytest.mark.parametrize("path, content_type, body", [
    ("/v1/forecast/av2", _MULTIPART, _UPLOAD),
    ("/v1/sessions", b"application/json", json.dumps({"lanes": [{"centerline": [[0, 0], [1, 0]] * 5000}]}).encode()),
    ("/v1/sessions/{id}/observe", b"application/json",
     json.dumps({"agents": [{"id": "AV", "is_ego": True, "state": [0, 0, 0, 0, 0]}] * 100}).encode()),
], ids=["av2", "sessions", "observe"])
def test_every_route_stops_reading_a_slow_body_at_the_body_timeout(export_artifacts, path, content_type, body):
    """POST /v1/forecast's bound, on every route that reads a body: a stalled sender gets 408 after the body timeout
    (these once waited for the rest of the body for as long as the client kept the connection)."""
    settings = Settings(warmup=False, featurize_processes=0, body_timeout_s=0.3)
    app = create_app(export_artifacts, settings, api_key="")
    with TestClient(app) as client:
        template = path
        path = path.replace("{id}", app.state.sessions.create(None).session_id)  # not over HTTP: 0.3 s is tight
        status, out, seconds = asgi_post(app, path, content_type, body, stall_after=100)
        scrape = client.get("/metrics").text
    assert status == 408 and out["reason"] == "body_timeout" and "body timeout of 0.3 s" in out["detail"], (status, out)
    assert 0.3 <= seconds < 3, seconds
    route = template.replace("{id}", "{session_id}")
    assert sample(scrape, "vrd_requests_total", route=route, status="408") == 1
    assert len(app.state.uploads) == 0


def test_a_frame_to_an_unknown_session_gets_its_404_before_its_body(export_artifacts):
    """A car whose session expired is told so from the path at once, without its frame's body being read or parsed
    (once the server waited for the body and parsed it on the featurizing thread first)."""
    app = create_app(export_artifacts, Settings(warmup=False, featurize_processes=0, body_timeout_s=5), api_key="")
    frame = json.dumps({"agents": [{"id": "AV", "is_ego": True, "state": [0, 0, 0, 0, 0]}]}).encode()
    with TestClient(app):
        status, out, seconds = asgi_post(app, "/v1/sessions/expired-id/observe", b"application/json", frame,
                                         stall_after=5)
    assert status == 404 and "'expired-id' is unknown or has expired" in out["detail"], (status, out)
    assert seconds < 2, seconds  # not the body timeout's 5 s


@pytest.mark.parametrize("path", ["/v1/forecast", "/v1/forecast/av2", "/v1/sessions", "/v1/sessions/{id}/observe"])
def test_a_compressed_body_is_a_415_naming_its_coding(client, path):
    """A gzip body (a client or proxy that compresses uploads) is refused with 415 and ``Accept-Encoding: identity``,
    on every route that reads a body; it was parsed as it came, a 422 "Invalid JSON" on a body that was valid."""
    import gzip

    path = path.replace("{id}", client.app.state.sessions.create(None).session_id)
    body = json.dumps(make_request(num_agents=2, horizon_s=1.0)).encode()
    response = client.post(path, content=gzip.compress(body),
                           headers={"content-type": "application/json", "content-encoding": "gzip"})
    assert response.status_code == 415, response.text
    assert response.json()["detail"] == "Content-Encoding 'gzip' is not accepted: send the body uncompressed"
    assert response.headers["accept-encoding"] == "identity"
    if path == "/v1/forecast":
        identity = client.post(path, content=body, headers={"content-type": "application/json",
                                                            "content-encoding": "identity"})
        assert identity.status_code == 200, identity.text


@pytest.mark.parametrize("path, content_type", [
    ("/v1/forecast", b"application/json"), ("/v1/forecast/av2", _MULTIPART), ("/v1/sessions", b"application/json"),
    ("/v1/sessions/{id}/observe", b"application/json"),
], ids=["forecast", "av2", "sessions", "observe"])
def test_a_client_that_disconnects_mid_upload_is_a_499_not_a_500(export_artifacts, path, content_type):
    """A car that loses its link while sending its body is logged and counted as 499 (client closed request, as
    nginx logs it), not a 500 with a traceback: an alert on the server's 5xx once fired for every dropped upload."""
    app = create_app(export_artifacts, Settings(warmup=False, featurize_processes=0), api_key="")
    with TestClient(app) as client:
        path = path.replace("{id}", app.state.sessions.create(None).session_id)
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
                 "headers": [(b"content-type", content_type), (b"content-length", b"1000")],
                 "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}
        messages = iter([{"type": "http.request", "body": b'{"agents": [', "more_body": True}])
        sent = []

        async def receive():
            return next(messages, {"type": "http.disconnect"})  # the link is gone

        async def send(message):
            sent.append(message)

        asyncio.run(app(scope, receive, send))  # raises nothing
        scrape = client.get("/metrics").text
    assert [m["status"] for m in sent if m["type"] == "http.response.start"] == [499]
    route = "/v1/sessions/{session_id}/observe" if "observe" in path else path
    assert sample(scrape, "vrd_requests_total", route=route, status="499") == 1
    assert 'status="500"' not in scrape and len(app.state.uploads) == 0


def test_overload_over_http_is_200_or_503_with_retry_after(export_artifacts):
    settings = Settings(max_batch_size=1, max_queue=2, queue_timeout_ms=5_000, warmup=False)
    app = create_app(export_artifacts, settings, api_key="")
    slow = SlowRuntime(app.state.runtime)
    app.state.batcher.runtime = slow
    body = make_request(num_agents=3, horizon_s=1.0)

    async def load():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            tasks = [asyncio.create_task(http.post("/v1/forecast", json=body)) for _ in range(6)]
            await asyncio.sleep(1.0)
            slow.release.set()
            responses = await asyncio.gather(*tasks)
            scrape = (await http.get("/metrics")).text
        return responses, scrape

    responses, scrape = asyncio.run(load())
    codes = sorted(r.status_code for r in responses)
    # All six arrive before the worker takes any: two are admitted (and served), four are turned away at the door.
    assert codes == [200] * 2 + [503] * 4, codes
    for r in responses:
        if r.status_code == 503:
            assert int(r.headers["retry-after"]) >= 1
            assert r.json()["reason"] == "queue_full" and "queue is full" in r.json()["detail"]
    rejected = sample(scrape, "vrd_rejections_total", reason="queue_full")
    assert rejected == codes.count(503)
    assert app.state.batcher.close(10)


def test_opening_sessions_past_the_queue_is_503_with_retry_after(export_artifacts, monkeypatch):
    """Opening a session takes a place in the queue like a forecast: its map is parsed on the featurizing thread.
    Once, a flood of session maps waited for that thread without bound, each holding its body, and never got a 503."""
    import serve.app

    settings = Settings(max_queue=2, queue_timeout_ms=5_000, warmup=False, featurize_processes=0)
    app = create_app(export_artifacts, settings, api_key="")
    release, prepare = threading.Event(), serve.app.MapArrays.of

    class HeldMap(serve.app.MapArrays):
        @classmethod
        def of(cls, body):
            release.wait(10)
            return prepare(body)

    monkeypatch.setattr(serve.app, "MapArrays", HeldMap)

    async def flood():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            tasks = [asyncio.create_task(http.post("/v1/sessions", json={})) for _ in range(6)]
            await asyncio.sleep(0.5)
            release.set()
            return await asyncio.gather(*tasks)

    responses = asyncio.run(flood())
    # All six arrive while the first map is being prepared: two are admitted (and opened), four are turned away.
    assert sorted(r.status_code for r in responses) == [201] * 2 + [503] * 4
    for r in responses:
        if r.status_code == 503:
            assert int(r.headers["retry-after"]) >= 1 and r.json()["reason"] == "queue_full", r.text
    assert app.state.batcher.queue_depth == 0 and len(app.state.sessions) == 2  # the places were given back
    assert app.state.batcher.close(10)


def sample(text: str, name: str, default: float | None = None, **labels) -> float:
    """The value of sample ``name`` with ``labels`` in a scrape; ``default`` where it is absent (else an error)."""
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()):
                return s.value
    if default is not None:
        return default
    raise AssertionError(f"no sample {name}{labels} in the scrape")


def test_probes_and_metrics(client):
    assert client.get("/livez").json() == {"status": "ok"}
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").status_code == 200
    # The client is shared by this module's tests: each counter is checked by what this test adds to it.
    counted = [("vrd_requests_total", {"route": "/v1/forecast", "status": "200"}),
               ("vrd_requests_total", {"route": "/v1/forecast", "status": "422"}), ("vrd_batch_size_count", {}),
               *(("vrd_stage_seconds_count", {"stage": stage}) for stage in ("queue", "featurize", "encode", "dream",
                                                                            "total"))]  # fmt: skip
    before = client.get("/metrics").text
    start = [sample(before, name, default=0.0, **labels) for name, labels in counted]
    for _ in range(2):
        assert client.post("/v1/forecast", json=make_request(num_agents=3)).status_code == 200
    assert client.post("/v1/forecast", json={"agents": []}).status_code == 422
    response = client.get("/metrics")
    assert response.headers["content-type"].startswith("text/plain")
    text = response.text
    added = {(name, *labels.values()): sample(text, name, **labels) - s0 for (name, labels), s0 in zip(counted, start)}
    # two answers, one 422; the two answers each in a batch of their own (sent one after the other), through every
    # stage (the 422 is refused before any)
    assert added == {key: 1 if key[-1] == "422" else 2 for key in added}
    assert sample(text, "vrd_requests_in_flight") == 1  # this scrape
    assert sample(text, "vrd_queue_depth") == 0
    assert sample(text, "vrd_sessions_open") == len(client.app.state.sessions)

    lifecycle = client.app.state.lifecycle
    lifecycle.draining = True
    try:
        response = client.get("/readyz")
        assert response.status_code == 503 and response.json()["reason"] == "shutting_down"
        assert response.headers["retry-after"]
        assert client.get("/livez").status_code == 200
    finally:
        lifecycle.draining = False


def test_a_fault_of_the_server_is_a_json_500_with_the_request_id(export_artifacts, monkeypatch):
    """An unexpected exception (a bug) is answered with a JSON 500 whose detail and ``X-Request-ID`` give the
    request's id, and the request's log line says what failed: it was Starlette's text/plain "Internal Server
    Error" without the id, so the client had nothing to quote to find the traceback."""
    import logging

    app = create_app(export_artifacts, Settings(warmup=False, featurize_processes=0), api_key="")
    lines = []
    handler = logging.Handler()
    handler.emit = lambda record: lines.append(record.getMessage())
    logging.getLogger("serve").addHandler(handler)

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    try:
        with TestClient(app, raise_server_exceptions=False) as local:
            monkeypatch.setattr(app.state.sessions, "create", broken)
            response = local.post("/v1/sessions", json={"lanes": [{"centerline": [[0, 0], [1, 0]]}]})
            scrape = local.get("/metrics").text
    finally:
        logging.getLogger("serve").removeHandler(handler)
    request_id = response.headers["x-request-id"]
    assert response.status_code == 500 and response.headers["content-type"] == "application/json"
    assert response.json() == {"detail": f"internal server error (request {request_id}: the server's log has what "
                                         "failed)"}
    record = next(json.loads(line) for line in lines if request_id in line)
    assert (record["status"], record["error"]) == (500, "RuntimeError: a bug")
    assert sample(scrape, "vrd_requests_total", route="/v1/sessions", status="500") == 1


def test_each_request_writes_one_json_line_to_stderr_with_the_id_of_its_response(export_artifacts, monkeypatch,
                                                                                   capsys):
    """docs/serving.md: each request writes one JSON line to stderr (id, path, status, duration, timings), and its
    response's ``X-Request-ID`` is that id. The service's handler is set up afresh on this test's stderr (one made
    by an earlier test holds the stderr of its time), as ``vrd serve`` sets it up on the process's."""
    import serve.app

    fresh = [h for h in serve.app.log.handlers if not getattr(h, "_vrd_serve", False)]
    monkeypatch.setattr(serve.app.log, "handlers", fresh)  # restored, with the earlier handler, after the test
    app = create_app(export_artifacts, Settings(warmup=False, featurize_processes=0), api_key="")
    capsys.readouterr()
    with TestClient(app) as local:
        sent = [local.post("/v1/forecast", json=make_request(num_agents=3)), local.get("/v1/model"),
                local.post("/v1/forecast", json={"agents": []}), local.get("/no/such/path")]
    out, err = capsys.readouterr()
    requests = [json.loads(line) for line in err.splitlines() if '"event": "request"' in line]
    assert [(r["request_id"], r["path"], r["status"]) for r in requests] == [
        (response.headers["x-request-id"], response.request.url.path, response.status_code) for response in sent]
    assert len({r["request_id"] for r in requests}) == len(sent)
    assert all(r["duration_ms"] > 0 for r in requests) and "timing_ms" in requests[0]
    assert '"event": "request"' not in out


def test_requests_answered_before_routing_are_counted_under_their_route(export_artifacts):
    """``vrd_requests_total`` counts each request under its route template, also those the middleware answers before
    routing (a 413 by Content-Length, a bad Content-Length's 400, the API key's 401); they were all ``unmatched``,
    so a dashboard could not tell which route was refused. A path no route serves stays ``unmatched``, and the
    viewer's files count under their mount, ``/static``."""
    app = create_app(export_artifacts, Settings(warmup=False, featurize_processes=0, max_body_bytes=1000),
                     api_key="k")
    key = {"Authorization": "Bearer k"}
    with TestClient(app) as client:
        sent = [
            client.post("/v1/forecast", content=b"x" * 1001, headers=key),  # 413 by Content-Length
            client.post("/v1/sessions/abc/observe", content=b"x" * 1001, headers=key),  # 413
            client.post("/v1/forecast", content=b"{}", headers={**key, "content-length": "-2"}),  # 400
            client.get("/v1/model"),  # 401
            client.get("/v1/model"),  # 401
            client.get("/no/such/path", headers=key),  # 404
            client.get("/static/viewer.js"),  # the viewer's files: once "unmatched"
            client.get("/static/no-such-file.js"),  # 404
            client.get("/static/", follow_redirects=False),  # 404: once counted as the viewer's page, "/"
        ]
        scrape = client.get("/metrics", headers=key).text
    assert [r.status_code for r in sent] == [413, 413, 400, 401, 401, 404, 200, 404, 404]
    counted = {(s.labels["route"], s.labels["status"]): s.value for family in text_string_to_metric_families(scrape)
               for s in family.samples if s.name == "vrd_requests_total"}
    assert counted == {("/v1/forecast", "413"): 1, ("/v1/sessions/{session_id}/observe", "413"): 1,
                       ("/v1/forecast", "400"): 1, ("/v1/model", "401"): 2, ("unmatched", "404"): 1,
                       ("/static", "200"): 1, ("/static", "404"): 2}
    app.state.batcher.close(5)


def test_each_stage_is_observed_once_per_forecast(export_artifacts):
    """``vrd_stage_seconds`` holds one observation per stage for each forecast answered, on every forecast route,
    however many waits a route has: a session frame waited for the featurizing thread twice (to be parsed, then
    featurized) and counted two ``featurize_wait`` s, opening a session counted one, and the AV2 route and frames
    counted no ``read``, so no stage's count or mean matched what the clients did."""
    app = create_app(export_artifacts, Settings(warmup=False, featurize_processes=0, queue_timeout_ms=60_000),
                     api_key="")
    frame = {"agents": [{"id": "AV", "is_ego": True, "state": [0.0, 0.0, 0.0, 8.0, 0.0]},
                        {"id": "car", "state": [-9.0, 0.0, 0.0, 8.0, 0.0]}], "horizon_s": 1.0}
    with TestClient(app) as client:
        answered = [client.post("/v1/forecast", json=make_request(num_agents=3, horizon_s=1.0)) for _ in range(2)]
        session = client.post("/v1/sessions", json={"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}).json()
        answered += [client.post(f"/v1/sessions/{session['session_id']}/observe", json=frame) for _ in range(3)]
        assert client.post("/v1/forecast", json={"agents": []}).status_code == 422  # not a forecast
        scrape = client.get("/metrics").text
    assert [r.status_code for r in answered] == [200] * 5
    for stage in ("read", "featurize_wait", "featurize", "queue", "encode", "dream", "total"):
        assert sample(scrape, "vrd_stage_seconds_count", stage=stage) == 5, stage


def test_api_key(export_artifacts, tmp_path, monkeypatch):
    with TestClient(create_app(export_artifacts, Settings(warmup=False), api_key="s3cret")) as keyed:
        assert keyed.get("/livez").status_code == 200 and keyed.get("/readyz").status_code == 200
        # The viewer's page and files hold no data, and the page must load before it can ask for the key.
        assert keyed.get("/").status_code == 200 and keyed.get("/static/viewer.js").status_code == 200
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}):
            for method, path in (("get", "/healthz"), ("get", "/metrics"), ("get", "/v1/model"),
                                 ("get", "/openapi.json"), ("post", "/v1/forecast"), ("post", "/v1/sessions")):
                response = getattr(keyed, method)(path, headers=headers)
                assert response.status_code == 401, (path, headers)
                assert response.headers["www-authenticate"] == "Bearer"
        good = {"Authorization": "Bearer s3cret"}
        assert keyed.get("/v1/model", headers=good).status_code == 200
        assert keyed.post("/v1/forecast", json=make_request(num_agents=3), headers=good).status_code == 200
    key_file = tmp_path / "key"
    key_file.write_text("from-file\n")
    assert load_api_key(key_file, environ={}) == "from-file"
    assert load_api_key(None, environ={"VRD_API_KEY": "from-env"}) == "from-env"
    assert load_api_key(None, environ={}) is None
    with pytest.raises(ValueError, match="empty"):
        load_api_key(None, environ={"VRD_API_KEY": " "})
    key_file.write_text("first-line\nsecond line\n")  # once the whole file: a key no header could carry
    assert load_api_key(key_file, environ={}) == "first-line"
    key_file.write_bytes(b"\xff\xfekey")  # once UnicodeDecodeError's message alone, naming no file
    with pytest.raises(ValueError, match=f"^cannot read the API key file {key_file}: 'utf-8' codec can't decode"):
        load_api_key(key_file, environ={})
    monkeypatch.setenv("VRD_API_KEY", "env-key")
    with TestClient(create_app(export_artifacts, Settings(warmup=False))) as from_env:
        assert from_env.get("/v1/model").status_code == 401
        assert from_env.get("/v1/model", headers={"Authorization": "Bearer env-key"}).status_code == 200


@pytest.mark.parametrize("content_length", [b"9000000", b"100"], ids=["over-the-limit", "within-it"])
def test_a_client_without_the_key_gets_401_before_any_body_is_read(export_artifacts, content_length):
    """With an API key, a client without it is answered 401 before its body is read or its Content-Length judged
    (its 413 once came first: the server read, and sized, bodies from anyone), on every route that needs the key;
    the probes stay open, and a body over the limit from a client with the key is still a 413."""
    settings = Settings(warmup=False, featurize_processes=0, max_body_bytes=1000)
    app = create_app(export_artifacts, settings, api_key="s3cret")

    async def call(method: str, path: str, headers: list) -> tuple[int, int]:
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
                 "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
                 "headers": [(b"content-type", b"application/json"), (b"content-length", content_length), *headers],
                 "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}
        reads, statuses = [], []

        async def receive():
            reads.append(path)
            return {"type": "http.request", "body": b"x" * 100, "more_body": True}

        async def send(message):
            if message["type"] == "http.response.start":
                statuses.append(message["status"])

        await app(scope, receive, send)
        return statuses[0], len(reads)

    with TestClient(app):
        keyed = [("post", "/v1/forecast"), ("post", "/v1/forecast/av2"), ("post", "/v1/sessions"),
                 ("post", "/v1/sessions/abc/observe"), ("delete", "/v1/sessions/abc"), ("get", "/v1/model")]
        for method, path in keyed:
            assert asyncio.run(call(method.upper(), path, [])) == (401, 0), path
        if content_length == b"9000000":
            good = [(b"authorization", b"Bearer s3cret")]
            assert asyncio.run(call("POST", "/v1/forecast", good)) == (413, 0)
            assert asyncio.run(call("GET", "/livez", [])) == (413, 0)  # open: no key asked, the limit holds
        else:
            assert asyncio.run(call("GET", "/livez", []))[0] == 200 and asyncio.run(call("GET", "/readyz", []))[0] == 200


def test_the_api_keys_scheme_is_case_insensitive(export_artifacts):
    """RFC 9110 (11.1): an authentication scheme is matched without regard to case, and one or more spaces part it
    from the credentials; a client library that sends ``bearer <key>`` got a 401 with the right key. The key itself
    is compared exactly."""
    with TestClient(create_app(export_artifacts, Settings(warmup=False), api_key="s3cret")) as keyed:
        for header in ("Bearer s3cret", "bearer s3cret", "BEARER s3cret", "Bearer   s3cret"):
            assert keyed.get("/v1/model", headers={"Authorization": header}).status_code == 200, header
        for header in ("Bearer S3CRET", "Basic s3cret", "Bearers3cret", "Bearer s3cret x", "s3cret"):
            assert keyed.get("/v1/model", headers={"Authorization": header}).status_code == 401, header


def test_spinning_is_a_setting_that_reaches_the_sessions(export_artifacts, monkeypatch):
    """``--allow-spinning`` and ``--intra-op-threads`` (README's table: the worker's onnxruntime threads) reach every
    graph's session options."""
    for given, expected, threads in ((None, "0", None), ("true", "1", "2")):
        if given is not None:
            monkeypatch.setenv("VRD_ALLOW_SPINNING", given)
            monkeypatch.setenv("VRD_INTRA_OP_THREADS", threads)
        app = create_app(export_artifacts, Settings.from_env(), api_key="")
        try:
            for session in app.state.runtime.sessions.values():
                options = session.get_session_options()
                assert options.get_session_config_entry("session.intra_op.allow_spinning") == expected
                assert options.intra_op_num_threads == int(threads or 1)  # 1 by default
        finally:
            app.state.featurizer.close()
            app.state.batcher.close(5)


def test_loopback_detection():
    from serve.__main__ import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.1.2.3")


def test_serve_binds_locally_by_default_and_warns_when_bound_elsewhere(monkeypatch, tmp_path):
    """README: the server binds to 127.0.0.1 by default and warns at start-up when bound elsewhere."""
    import logging

    import serve.app
    from serve.__main__ import main
    from serve.runtime import ArtifactError

    def stop(*args, **kwargs):  # after the warning, before anything loads
        raise ArtifactError("stopped by the test")

    monkeypatch.setattr(serve.app, "create_app", stop)
    monkeypatch.delenv("VRD_API_KEY", raising=False)
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("serve").addHandler(handler)
    try:
        for host in ((), ("--host", "0.0.0.0")):
            with pytest.raises(SystemExit) as stopped:
                main(["--artifacts", str(tmp_path), *host])
            assert stopped.value.code == 2
    finally:
        logging.getLogger("serve").removeHandler(handler)
    assert [r.getMessage() for r in records if r.levelno == logging.WARNING] == [
        "binding to 0.0.0.0: the service is reachable from other machines and asks for no API key "
        "(set $VRD_API_KEY or --api-key-file)"
    ]


@pytest.mark.parametrize("workers", ["2", "0"])
def test_several_workers_are_refused_in_one_line(workers, tmp_path, capsys):
    """uvicorn's workers share one port and each holds its own sessions, metrics and limits: with ``--workers 2`` a
    session's frames got 404 from the other worker (1 of 6 frames in a run), each scrape of /metrics gave one
    worker's counts, and at SIGTERM a stalled upload held the exit for the whole body timeout (10 s, then a 408)
    where one worker answers it 503 at once. Refused before anything loads, saying what to do instead."""
    from serve.__main__ import main

    with pytest.raises(SystemExit) as stopped:
        main(["--artifacts", str(tmp_path / "unread"), "--workers", workers])
    assert stopped.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"vrd serve: error: --workers is {workers}; it must be 1: a worker's sessions, metrics and limits are its own "
        "and uvicorn's workers share one port, so run one vrd serve per port behind the load balancer")


def test_a_setting_of_the_wrong_kind_in_the_environment_is_named(monkeypatch, capsys):
    """VRD_MAX_AGENTS=lots was int()'s traceback at start-up, and VRD_DOCS=maybe read as off."""
    from serve.__main__ import main

    with pytest.raises(ValueError, match=r"^\$VRD_DOCS is 'maybe': not a boolean \(1, true, yes, on, 0, false, no, off\)$"):
        Settings.from_env({"VRD_DOCS": "maybe"})
    assert Settings.from_env({"VRD_DOCS": "On", "VRD_ALLOW_SPINNING": "0", "VRD_QUEUE_TIMEOUT_MS": "250"}) == Settings(
        docs=True, allow_spinning=False, queue_timeout_ms=250.0)
    monkeypatch.setenv("VRD_MAX_AGENTS", "lots")
    with pytest.raises(SystemExit) as stopped:
        main(["--artifacts", "unused"])
    assert stopped.value.code == 2
    assert capsys.readouterr().err.strip() == "vrd serve: error: $VRD_MAX_AGENTS is 'lots': not an integer"


@pytest.mark.parametrize("flags, line", [
    (["--max-batch-size", "0"], "--max-batch-size is 0; it must be at least 1"),
    (["--featurize-threads", "0"], "--featurize-threads is 0; it must be at least 1"),
    (["--featurize-processes", "-1"], "--featurize-processes is -1; it must be at least 0"),
    (["--queue-timeout-ms", "0"], "--queue-timeout-ms is 0.0; it must be a finite number above 0"),
    (["--session-ttl-s", "inf"], "--session-ttl-s is inf; it must be a finite number above 0"),
    (["--max-batch-wait-ms", "nan"], "--max-batch-wait-ms is nan; it must be a finite number at least 0"),
    (["--max-agents", "0"], "--max-agents is 0; it must be at least 1"),
    (["--max-uploads", "0"], "--max-uploads is 0; it must be at least 1"),
    (["--body-timeout-s", "0"], "--body-timeout-s is 0.0; it must be a finite number above 0"),
    (["--max-body-bytes", "2000", "--max-body-bytes-in-flight", "1000"],
     "--max-body-bytes-in-flight is 1000; it must be 0 (the default budget) or at least max_body_bytes (2000): a "
     "body of the size limit must fit"),
    (["--port", "70000"], "--port is 70000; it must be 0 to 65535"),
    (["--keep-alive-s", "0"], "--keep-alive-s is 0.0; it must be a finite number above 0"),
    # the rest of README's list: counts below 1, a negative thread count, a negative or non-finite time
    (["--max-queue", "0"], "--max-queue is 0; it must be at least 1"),
    (["--max-sessions", "0"], "--max-sessions is 0; it must be at least 1"),
    (["--max-body-bytes", "0"], "--max-body-bytes is 0; it must be at least 1"),
    (["--intra-op-threads", "-1"], "--intra-op-threads is -1; it must be at least 0"),
    (["--drain-timeout-s", "-1"], "--drain-timeout-s is -1.0; it must be a finite number at least 0"),
    (["--shutdown-delay-s", "inf"], "--shutdown-delay-s is inf; it must be a finite number at least 0"),
], ids=lambda v: v[0] if isinstance(v, list) else "")
def test_a_setting_out_of_its_bounds_is_one_line_naming_the_flag(flags, line, tmp_path, capsys):
    """Once a traceback (a batch size or featurizing threads of 0: the server failed half-built), or a server that
    started and answered every request 503 (a queue timeout of 0), 404 (a session TTL of 0) or 500 (an infinite TTL
    in Retry-After). Checked before anything loads."""
    from serve.__main__ import main

    with pytest.raises(SystemExit) as stopped:
        main(["--artifacts", str(tmp_path / "unread"), *flags])
    assert stopped.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == f"vrd serve: error: {line}"


def test_vrd_serve_keeps_the_environments_settings_that_have_no_flag(monkeypatch, tmp_path):
    """VRD_INTER_OP_THREADS and VRD_WARMUP (no flag of their own) were dropped by ``vrd serve``: it built its settings
    from the flags alone, and with ``--workers N`` wrote the defaults over them for the workers."""
    import serve.app
    from serve.__main__ import main
    from serve.runtime import ArtifactError

    given = []

    def stop(artifacts_dir, settings, api_key=None):
        given.append(settings)
        raise ArtifactError("stopped by the test")

    monkeypatch.setattr(serve.app, "create_app", stop)
    monkeypatch.setenv("VRD_INTER_OP_THREADS", "3")
    monkeypatch.setenv("VRD_WARMUP", "off")
    monkeypatch.setenv("VRD_MAX_AGENTS", "12")
    with pytest.raises(SystemExit):
        main(["--artifacts", str(tmp_path), "--max-queue", "5"])
    [settings] = given
    assert (settings.inter_op_threads, settings.warmup, settings.max_agents, settings.max_queue) == (3, False, 12, 5)


def test_the_drain_timeout_reaches_uvicorn_rounded_up(monkeypatch, tmp_path):
    """uvicorn cancels the requests still running after ``timeout_graceful_shutdown`` (whole seconds). With
    ``--workers N`` it was int(--drain-timeout-s): 0.5 s gave 0, which cancelled admitted requests at SIGTERM at once."""
    import serve.app
    import serve.lifecycle
    from serve.__main__ import main

    given = {}

    class App:
        class state:
            lifecycle = None

    class Server:
        def __init__(self, config, lifecycle, shutdown_delay_s):
            given["timeout_graceful_shutdown"] = config.timeout_graceful_shutdown

        def run(self):
            pass

    monkeypatch.setattr(serve.app, "create_app", lambda *args, **kwargs: App())
    monkeypatch.setattr(serve.lifecycle, "DrainingServer", Server)
    for drain, expected in (("0.5", 1), ("2.5", 3), ("0", 1)):
        main(["--artifacts", str(tmp_path), "--drain-timeout-s", drain])
        assert given["timeout_graceful_shutdown"] == expected, drain


def test_the_keep_alive_timeout_reaches_uvicorn(monkeypatch, tmp_path):
    """Behind a load balancer, the server's idle keep-alive must outlast the balancer's (60 s on AWS's ALB), or the
    balancer sends a request on a connection the server is closing and answers it 502: uvicorn's fixed 5 s could not
    be raised. The default stays uvicorn's."""
    import serve.app
    import serve.lifecycle
    from serve.__main__ import main

    given = []

    class App:
        class state:
            lifecycle = None

    class Server:
        def __init__(self, config, lifecycle, shutdown_delay_s):
            given.append(config.timeout_keep_alive)

        def run(self):
            pass

    monkeypatch.setattr(serve.app, "create_app", lambda *args, **kwargs: App())
    monkeypatch.setattr(serve.lifecycle, "DrainingServer", Server)
    main(["--artifacts", str(tmp_path), "--keep-alive-s", "75"])
    main(["--artifacts", str(tmp_path)])
    assert given == [75.0, 5.0]


def test_the_log_level_reaches_the_services_log_lines(export_artifacts, monkeypatch, capsys):
    """``--log-level warning`` quieted uvicorn only: create_app set the service's logger back to INFO, one line per
    request. An unknown level was uvicorn's KeyError traceback once the model had loaded; now argparse's one line."""
    import logging

    import serve.lifecycle
    from serve.__main__ import main

    class Server:
        def __init__(self, config, lifecycle, shutdown_delay_s):
            self.app = config.app

        def run(self):
            self.app.state.batcher.close(5)  # served nothing

    logger = logging.getLogger("serve")
    monkeypatch.setattr(serve.lifecycle, "DrainingServer", Server)
    monkeypatch.setenv("VRD_WARMUP", "off")
    monkeypatch.setenv("VRD_FEATURIZE_PROCESSES", "0")
    try:
        main(["--artifacts", str(export_artifacts), "--log-level", "warning"])  # create_app runs: the real one
        assert logger.level == logging.WARNING
        main(["--artifacts", str(export_artifacts)])
        assert logger.level == logging.INFO
    finally:
        logger.setLevel(logging.INFO)
    with pytest.raises(SystemExit) as stopped:
        main(["--artifacts", str(export_artifacts), "--log-level", "bogus"])
    assert stopped.value.code == 2
    assert "vrd serve: error: argument --log-level: invalid choice: 'bogus'" in capsys.readouterr().err.splitlines()[-1]


def test_a_setting_out_of_its_bounds_in_the_environment_is_named():
    with pytest.raises(ValueError, match=r"^\$VRD_MAX_QUEUE is '0'; it must be at least 1$"):
        Settings.from_env({"VRD_MAX_QUEUE": "0"})


def test_a_session_budget_under_one_window_is_refused_at_start_up(export_artifacts, capsys):
    """No session could ever open: each was a 422 blaming its map, however small."""
    from serve.__main__ import main

    with pytest.raises(SystemExit) as stopped:
        main(["--artifacts", str(export_artifacts), "--max-agents", "10",
              "--max-session-bytes", "1000"])
    assert stopped.value.code == 2
    window = 40 * 10 * (5 * 8 + 16 + 1)
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"vrd serve: error: --max-session-bytes is 1000; it must be at least one session's window at its most "
        f"(40 frames of max_agents 10, 57 bytes each: {window})")


def test_a_non_finite_forecast_is_never_served(client, monkeypatch):
    runtime = client.app.state.runtime
    dream = runtime.dream

    def overflowing(*args, **kwargs):
        positions = dream(*args, **kwargs)
        positions[:, 0, 5] = np.inf
        return positions

    monkeypatch.setattr(runtime, "dream", overflowing)
    response = client.post("/v1/forecast", json=make_request(num_agents=3))
    assert response.status_code == 422
    assert "not finite" in response.json()["detail"][0]["msg"]


def test_openapi_documents_every_status(client):
    paths = client.get("/openapi.json").json()["paths"]
    want = {
        ("/v1/forecast", "post"): {"200", "400", "401", "405", "408", "413", "415", "422", "503"},
        ("/v1/forecast/av2", "post"): {"200", "400", "401", "405", "408", "413", "415", "422", "503"},
        ("/v1/sessions", "post"): {"201", "400", "401", "405", "408", "413", "415", "422", "503"},
        ("/v1/sessions/{session_id}/observe", "post"): {"200", "400", "401", "404", "405", "408", "413", "415",
                                                       "422", "503"},
        ("/v1/sessions/{session_id}", "delete"): {"204", "400", "401", "404", "405", "413"},
        ("/readyz", "get"): {"200", "405", "503"},
        ("/livez", "get"): {"200", "405"},
        ("/v1/model", "get"): {"200", "401", "405"},
    }
    for (path, method), statuses in want.items():
        assert statuses <= set(paths[path][method]["responses"]), (path, method, paths[path][method]["responses"].keys())


def test_interactive_docs_are_opt_in_and_the_schema_is_always_served(client, export_artifacts):
    """Swagger UI and ReDoc load their scripts from a CDN, which a deployment without internet cannot reach: they are
    served only with ``docs`` on (``vrd serve --docs``); ``/openapi.json`` always is. They were once always on."""
    assert [client.get(path).status_code for path in ("/docs", "/redoc")] == [404, 404]
    assert client.get("/openapi.json").json()["info"]["title"] == "VRD forecast service"
    with TestClient(create_app(export_artifacts, Settings(warmup=False, featurize_processes=0, docs=True),
                               api_key="")) as with_docs:
        swagger, redoc = with_docs.get("/docs"), with_docs.get("/redoc")
        assert swagger.status_code == 200 and "swagger-ui" in swagger.text and "/openapi.json" in swagger.text
        assert redoc.status_code == 200 and "redoc" in redoc.text
        assert with_docs.get("/openapi.json").status_code == 200
    assert Settings.from_env({"VRD_DOCS": "true"}).docs and not Settings.from_env({}).docs


def test_every_path_answers_a_method_it_does_not_serve_with_the_documented_405(client):
    """The router answers 405 on every path of the schema for the other methods, as every operation documents (it
    once documented none), with the body of the other errors and an Allow header of the methods the path serves."""
    schema = client.get("/openapi.json").json()
    for path, operations in schema["paths"].items():
        url = path.replace("{session_id}", "some-session")
        served = {method.upper() for method in operations}
        for method in {"GET", "POST", "PUT", "PATCH", "DELETE"} - served:
            response = client.request(method, url)
            assert response.status_code == 405 and response.json() == {"detail": "Method Not Allowed"}, (method, path)
            assert set(response.headers["allow"].split(", ")) == served, (method, path, response.headers["allow"])
        for method, operation in operations.items():
            assert operation["responses"]["405"]["content"]["application/json"]["schema"] == {
                "$ref": "#/components/schemas/ErrorBody"}, (method, path)


def test_sigterm_drains_admitted_requests_and_exits_0(export_artifacts):
    # The delay is long enough for a busy machine: readiness is checked at once, and the heavy requests sent then
    # are still being served when (on a slow machine) uvicorn stops listening and drains.
    process, url = start_server(export_artifacts, "--shutdown-delay-s", "4", "--drain-timeout-s", "30",
                                  "--queue-timeout-ms", "60000", probe="/readyz")
    try:
        body = make_request(num_agents=48, num_worlds=6)
        codes = []

        def post():
            codes.append(httpx.post(f"{url}/v1/forecast", json=body, timeout=60).status_code)

        process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 3
        while (ready := httpx.get(f"{url}/readyz", timeout=5)).status_code == 200 and time.monotonic() < deadline:
            time.sleep(0.05)  # the signal is handled between two ticks of the event loop
        assert ready.status_code == 503 and ready.json()["reason"] == "shutting_down"
        assert httpx.get(f"{url}/livez", timeout=5).status_code == 200
        threads = [threading.Thread(target=post) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(90)
        assert codes == [200] * 6
        assert process.wait(timeout=60) == 0
    finally:
        if process.poll() is None:
            process.kill()
        _, stderr = process.communicate()
    events = [json.loads(line).get("event") for line in stderr.splitlines() if line.startswith("{")]
    assert "shutdown" in events and "stopped" in events
    stopped = next(json.loads(line) for line in stderr.splitlines() if '"stopped"' in line)
    assert stopped["drained"] is True


def test_a_process_stopped_within_the_shutdown_delay_exits_at_once():
    """SIGTERM's delay is a timer: once a thread the interpreter waited for, so a server stopped otherwise within the
    delay (a SIGINT) left its process running out the rest of it (30 s here)."""
    import os
    import subprocess
    import sys

    from server_process import REPO

    code = ("import signal, uvicorn\n"
            "from serve.lifecycle import DrainingServer, Lifecycle\n"
            "server = DrainingServer(uvicorn.Config(None), Lifecycle(), shutdown_delay_s=30)\n"
            "server.handle_exit(signal.SIGTERM, None)\n"
            "assert not server.should_exit  # still serving, with /readyz failing, for the delay\n")
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert time.monotonic() - started < 10  # the imports, not the 30 s delay


def test_sigterm_does_not_wait_for_a_stalled_upload_and_logs_the_sessions_dropped(export_artifacts, monkeypatch):
    """On SIGTERM a body still on its way is not waited for: its request gets a 503 ``shutting_down`` (connection
    closed) at once, and the process exits well within the body timeout (a stalled upload once held the shutdown
    for up to that long). The "stopped" line says how many open sessions were dropped."""
    import socket

    monkeypatch.setenv("VRD_BODY_TIMEOUT_S", "30")
    process, url = start_server(export_artifacts, "--drain-timeout-s", "30", probe="/readyz")
    try:
        lanes = {"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}
        assert [httpx.post(f"{url}/v1/sessions", json=lanes, timeout=30).status_code for _ in range(2)] == [201] * 2
        port = int(url.rsplit(":", 1)[1])
        # Waits past the body timeout, so that the old behaviour fails the assertions below rather than hangs (a
        # killed server can leave its featurizing process holding the log pipe).
        stalled = socket.create_connection(("127.0.0.1", port), timeout=45)
        stalled.sendall(b"POST /v1/forecast HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                        b"Content-Length: 1000\r\n\r\n{\"agents\": [")  # and then nothing more
        time.sleep(0.5)  # its request is in read_body
        signalled = time.monotonic()
        process.send_signal(signal.SIGTERM)
        answer = b""
        while chunk := stalled.recv(65536):
            answer += chunk
        assert process.wait(timeout=45) == 0
        exit_s = time.monotonic() - signalled
    finally:
        if process.poll() is None:
            process.kill()
        _, stderr = process.communicate()
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 503") and b"connection: close" in head.lower(), answer
    assert json.loads(body)["reason"] == "shutting_down"
    assert exit_s < 10, exit_s  # the body timeout is 30 s
    stopped = next(json.loads(line) for line in stderr.splitlines() if '"stopped"' in line)
    assert stopped["sessions_dropped"] == 2 and stopped["drained"] is True


# --- what a request's 503 and 422 come before, and what the queue timeout counts ------------------------------------
def _slow_chunks(body: bytes, chunks: int, seconds: float):
    """``body`` as an async stream of ``chunks`` parts spread over ``seconds``: a client on a poor link (httpx sends it
    chunked, with no Content-Length)."""

    async def stream():
        size = -(-len(body) // chunks)
        for start in range(0, len(body), size):
            await asyncio.sleep(seconds / chunks)
            yield body[start:start + size]

    return stream()


def test_a_slow_upload_to_an_idle_server_is_served(export_artifacts):
    """The queue timeout counts the wait for the featurizer and the worker, not the upload: a body that takes three
    queue timeouts to arrive at an idle server is served (it once got 503 queue_timeout, its upload counted as
    waiting)."""
    settings = Settings(warmup=False, featurize_processes=0, queue_timeout_ms=200)
    app = create_app(export_artifacts, settings, api_key="")
    body = json.dumps(make_request(num_agents=2, horizon_s=1.0)).encode()

    async def post():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            started = time.monotonic()
            response = await http.post("/v1/forecast", content=_slow_chunks(body, 6, 0.6),
                                       headers={"content-type": "application/json"})
            return response, time.monotonic() - started

    with TestClient(app):
        response, seconds = asyncio.run(post())
    assert response.status_code == 200, response.text
    assert seconds >= 0.6  # the upload took three queue timeouts
    assert response.json()["timing_ms"]["queue"] < settings.queue_timeout_ms


def test_a_cheap_422_of_the_av2_form_comes_before_a_full_queues_503(export_artifacts):
    """A bad request gets the 422 that no retry can cure, rather than a 503 that asks it to retry, wherever the fault
    is found without featurizing (as Triton validates a request before it queues it). The AV2 form's own fields are
    checked before the queue; its files, like a JSON body, only by featurizing, after it. Once, a full queue answered
    a malformed ``ego_plan`` 503."""
    settings = Settings(warmup=False, featurize_processes=0, max_queue=1)
    app = create_app(export_artifacts, settings, api_key="")
    files = {"scenario": ("scenario_x.parquet", b"PAR1 not a parquet"), "map": ("log_map_archive_x.json", b"{}")}
    horizon_steps = app.state.runtime.horizon_steps
    with TestClient(app) as client:
        held = app.state.batcher.admit()  # the queue is full
        try:
            cases = {
                "[[0, 0], [1": "ego_plan",  # not JSON
                json.dumps([[0, 0, 0]]): "ego_plan",  # a point of three numbers
                json.dumps([[i, 0] for i in range(horizon_steps + 1)]): "ego_plan",  # longer than the horizon
                "[" + " " * (64 * 1024) + "]": "ego_plan",  # past the field's size bound, before it is parsed
            }
            for plan, field in cases.items():
                response = client.post("/v1/forecast/av2", files=files, data={"ego_plan": plan})
                assert response.status_code == 422, (plan[:40], response.text)
                assert response.json()["detail"][0]["loc"] == ["body", field], response.text
            bad_worlds = client.post("/v1/forecast/av2", files=files, data={"num_worlds": "99"})
            assert bad_worlds.status_code == 422 and "num_worlds" in bad_worlds.text
            # The files are featurized only once the request is queued: a full queue answers first.
            full = client.post("/v1/forecast/av2", files=files, data={"ego_plan": "[[1, 0]]"})
            assert full.status_code == 503 and full.json()["reason"] == "queue_full", full.text
        finally:
            held.release()
        # With room in the queue, the same files are featurized, and the bad parquet is a 422 naming it.
        bad_parquet = client.post("/v1/forecast/av2", files=files, data={"ego_plan": "[[1, 0]]"})
        assert bad_parquet.status_code == 422 and bad_parquet.json()["detail"][0]["loc"][:2] == ["body", "scenario"]


def test_a_real_uvicorn_serves_a_slow_upload_and_closes_a_stalled_one(export_artifacts):
    """Over real HTTP (uvicorn's parser, a raw socket): a body sent in pieces over three queue timeouts is served,
    and one that stalls gets its 408 at the body timeout on a connection the server then closes."""
    import socket

    import uvicorn

    from server_process import free_port

    settings = Settings(warmup=False, featurize_processes=0, queue_timeout_ms=200, body_timeout_s=1.0)
    app = create_app(export_artifacts, settings, api_key="")
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    body = json.dumps(make_request(num_agents=2, horizon_s=1.0)).encode()
    head = (f"POST /v1/forecast HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()

    def answer(sock) -> bytes:  # everything until the server closes the connection (or 10 s)
        sock.settimeout(10)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
        return data

    try:
        deadline = time.monotonic() + 30
        while not server.started:
            assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
            time.sleep(0.05)
        with socket.create_connection(("127.0.0.1", port)) as slow:
            slow.sendall(head)
            piece = len(body) // 6 + 1
            for start in range(0, len(body), piece):
                time.sleep(0.1)
                slow.sendall(body[start:start + piece])
            slow.sendall(b"GET /livez HTTP/1.1\r\nHost: test\r\nConnection: close\r\n\r\n")  # then close
            steady = answer(slow)
        with socket.create_connection(("127.0.0.1", port)) as stalled:
            stalled.sendall(head + body[:10])
            started = time.monotonic()
            timed_out, seconds = answer(stalled), time.monotonic() - started
    finally:
        server.should_exit = True
        thread.join(10)
        app.state.batcher.close(5)
    assert steady.startswith(b"HTTP/1.1 200"), steady[:300]
    assert timed_out.startswith(b"HTTP/1.1 408"), timed_out[:300]
    assert b'"reason":"body_timeout"' in timed_out and b"connection: close" in timed_out.lower()
    assert 1.0 <= seconds < 5, seconds  # answered at the body timeout, and the connection closed after it


def readme_serve_table() -> list[tuple[list[str], list[str], list[str]]]:
    """README's ``vrd serve`` flag table: each row's flags, environment variables and defaults, in order."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    header = "| `vrd serve` flag | environment | default | |"
    lines = readme[readme.index(header):].splitlines()[2:]
    rows = []
    for line in lines:
        if not line.startswith("| `--"):
            break
        flags, environ, default = (cell.strip() for cell in line.split("|")[1:4])
        names = [name.strip("`") for name in flags.split(", ")]
        variables = [name.strip("`") for name in environ.split(", ")] if environ else []
        rows.append((names, variables, [value.split(" (")[0] for value in default.split(", ")]))
    return rows


def served_options(monkeypatch, tmp_path, argv, environ=None, artifacts_flag=True) -> dict:
    """What ``vrd serve ARGV`` starts with under ENVIRON alone (no other ``VRD_*``): its settings, its API key and
    its shutdown delay, taken where the app and the server are built (nothing loads)."""
    import os

    import serve.app
    import serve.lifecycle
    from serve.__main__ import main

    given = {}

    class App:
        class state:
            lifecycle = None

    def build_app(artifacts, settings, api_key=None):
        given.update(artifacts=artifacts, settings=settings, api_key=api_key)
        return App()

    class Server:
        def __init__(self, config, lifecycle, shutdown_delay_s):
            given.update(shutdown_delay_s=shutdown_delay_s, keep_alive_s=config.timeout_keep_alive)

        def run(self):
            pass

    clean = {name: value for name, value in os.environ.items() if not name.startswith("VRD_")}
    monkeypatch.setattr(os, "environ", {**clean, **(environ or {})})
    monkeypatch.setattr(serve.app, "create_app", build_app)
    monkeypatch.setattr(serve.lifecycle, "DrainingServer", Server)
    main([*(["--artifacts", str(tmp_path)] if artifacts_flag else []), *argv])
    return given


def test_readme_serve_table_gives_each_flag_its_variable_and_default(monkeypatch, tmp_path):
    """README's ``vrd serve`` table, row by row: the default is what ``vrd serve`` starts with, and the flag and the
    variable (where the row has one) each set the same option."""
    key_file = tmp_path / "key"
    key_file.write_text("secret\n")
    defaults = served_options(monkeypatch, tmp_path, [])
    rows = readme_serve_table()
    assert len(rows) == 18
    #: A value other than the default plus 1, where that is out of bounds (a body budget of 1 byte).
    raised_to = {"max_body_bytes_in_flight": 2**30}
    for flags, variables, documented in rows:
        for position, flag in enumerate(flags):
            name = flag[2:].replace("-", "_")
            if name == "api_key_file":
                assert documented[position] == "none" and not defaults["api_key"]
                assert served_options(monkeypatch, tmp_path, [flag, str(key_file)])["api_key"] == "secret"
                assert served_options(monkeypatch, tmp_path, [], {variables[position]: "secret"})["api_key"] == "secret"
                continue

            def option(given, name=name):
                return given[name] if name in ("shutdown_delay_s", "keep_alive_s") else getattr(given["settings"], name)

            default = option(defaults)
            if documented[position] in ("off", "on"):
                assert default is (documented[position] == "on"), flag
                argv, word, expected = [flag], "on", True
            else:
                assert default == float(documented[position]), flag
                other = raised_to.get(name, default + 1)
                raw = str(type(default)(other))
                argv, word, expected = [flag, raw], raw, other
            assert option(served_options(monkeypatch, tmp_path, argv)) == expected, flag
            if variables:
                assert option(served_options(monkeypatch, tmp_path, [], {variables[position]: word})) == expected, flag


@pytest.mark.parametrize("flag, variable, documented", [
    ("--max-agents", "VRD_MAX_AGENTS", 256),  # "More than 256 agents or 1024 map polylines gets a 422"
    ("--max-polylines", "VRD_MAX_POLYLINES", 1024),
    ("--max-body-bytes", "VRD_MAX_BODY_BYTES", 8 * 2**20),  # "A body over 8 MB gets a 413" (MiB: 8,388,608)
    ("--intra-op-threads", "VRD_INTRA_OP_THREADS", 1),
])
def test_readme_limits_default_and_are_set_by_flag_or_variable(flag, variable, documented, monkeypatch, tmp_path):
    """README's "Errors and limits": the limits' defaults, set with ``vrd serve --max-agents/...`` or ``VRD_*``."""
    name = flag[2:].replace("-", "_")
    assert getattr(served_options(monkeypatch, tmp_path, [])["settings"], name) == documented
    assert getattr(served_options(monkeypatch, tmp_path, [flag, "7"])["settings"], name) == 7
    assert getattr(served_options(monkeypatch, tmp_path, [], {variable: "7"})["settings"], name) == 7


def test_the_artifacts_folder_can_come_from_vrd_artifacts(export_artifacts, monkeypatch, tmp_path, capsys):
    """README's second way to serve, ``VRD_ARTIFACTS=artifacts/ uvicorn serve.app:create_app --factory``: the
    factory, called with no argument, serves the folder the variable names; ``vrd serve`` takes it for a missing
    ``--artifacts`` too. Without either, each says what to give."""
    from serve.runtime import ArtifactError

    monkeypatch.setenv("VRD_ARTIFACTS", str(export_artifacts))
    with TestClient(create_app(settings=Settings(warmup=False, featurize_processes=0), api_key="")) as factory:
        served = factory.get("/v1/model").json()["encoder_sha256"]
    manifest = json.loads((export_artifacts / "manifest.json").read_text())
    assert served == manifest["graphs"]["encoder"]["sha256"]
    monkeypatch.delenv("VRD_ARTIFACTS")
    with pytest.raises(ArtifactError, match="^no artifacts folder: pass artifacts_dir or set VRD_ARTIFACTS$"):
        create_app(settings=Settings(warmup=False, featurize_processes=0), api_key="")
    given = served_options(monkeypatch, tmp_path, [], {"VRD_ARTIFACTS": "from/the/variable"}, artifacts_flag=False)
    assert given["artifacts"] == "from/the/variable"
    with pytest.raises(SystemExit) as stopped:
        served_options(monkeypatch, tmp_path, [], artifacts_flag=False)
    assert stopped.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "vrd serve: error: --artifacts is required (or set VRD_ARTIFACTS)")


def test_the_port_opens_only_once_the_graphs_are_loaded_and_warmed(export_artifacts, monkeypatch, tmp_path):
    """README: ``/readyz`` fails until the graphs are loaded and warmed. It can never answer then (its 503
    ``not_ready`` was documented but unreachable): ``create_app`` loads and warms the graphs before it returns a ready
    app, and ``vrd serve`` (as uvicorn's ``--factory``) builds the app before the server that opens the port, so a
    probe before then is refused its connection."""
    import serve.app
    import serve.lifecycle
    from serve.__main__ import main

    events = []
    monkeypatch.setattr(serve.app, "_warmup", lambda runtime: events.append("warmed"))  # the forecast itself: seconds
    app = create_app(export_artifacts, Settings(featurize_processes=0), api_key="")
    try:
        assert events == ["warmed"] and app.state.lifecycle.serving  # ready as it is returned, warmed before
    finally:
        app.state.featurizer.close()
        app.state.batcher.close(5)

    class App:
        class state:
            lifecycle = None

    class Server:
        def __init__(self, config, lifecycle, shutdown_delay_s):
            events.append("server built")

        def run(self):
            events.append("port opened")

    monkeypatch.setattr(serve.app, "create_app", lambda *args, **kwargs: (events.append("app built"), App())[1])
    monkeypatch.setattr(serve.lifecycle, "DrainingServer", Server)
    events.clear()
    main(["--artifacts", str(tmp_path)])
    assert events == ["app built", "server built", "port opened"]


def test_a_request_arriving_at_a_full_queue_is_turned_away_before_its_body_is_read():
    """``ArrivalAdmission``: a POST to a listed route, while ``check`` refuses, is answered 503 with ``Retry-After``
    and the refusal's reason without one ``receive`` (its body is never read) and without the app; a compressed
    body, another route or method, or a check that passes go on to the app."""
    from serve.admission import ArrivalAdmission

    refusing = {"on": True}

    def check():
        if refusing["on"]:
            raise Rejected(Reason.QUEUE_FULL, "the queue is full", retry_after_s=2.5)

    reached = []

    async def app(scope, receive, send):
        reached.append(scope["path"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    async def receive():
        raise AssertionError("the body was read")

    def call(path, method="POST", headers=()):
        sent = []

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "method": method, "path": path, "headers": list(headers)}
        asyncio.run(ArrivalAdmission(app, check, frozenset({"/v1/forecast"}))(scope, receive, send))
        start = next(m for m in sent if m["type"] == "http.response.start")
        body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
        return start["status"], dict(start["headers"]), body

    status, headers, body = call("/v1/forecast")
    assert status == 503 and headers[b"retry-after"] == b"3"  # whole seconds, rounded up
    assert json.loads(body) == {"detail": "the queue is full", "reason": "queue_full"}
    assert reached == []
    for path, method, headers in (("/v1/forecast", "POST", [(b"content-encoding", b"gzip")]),
                                  ("/v1/forecast/av2", "POST", []), ("/v1/forecast", "GET", [])):
        assert call(path, method, headers)[0] == 200
    assert reached == ["/v1/forecast", "/v1/forecast/av2", "/v1/forecast"]
    assert call("/v1/forecast", headers=[(b"content-encoding", b" Identity ")])[0] == 503  # identity is no coding
    refusing["on"] = False
    assert call("/v1/forecast")[0] == 200


def test_a_full_queue_answers_at_arrival_and_keeps_the_connection_for_the_next_request(export_artifacts):
    """Over real HTTP (uvicorn's parser, one raw keep-alive socket): with every queue place held, a forecast's whole
    body is sent and the 503 ``queue_full`` comes without the body being read; the server drops the unread body,
    so the same connection's next request, once a place is free, is served 200 (the body was not taken for a
    request of its own). The rejection is counted under its reason, and a gzip body still gets its 415. A client
    sending ``Expect: 100-continue`` gets the 503 before it sends any of its body."""
    import socket

    import uvicorn

    from server_process import free_port

    settings = Settings(warmup=False, featurize_processes=0, max_queue=2)
    app = create_app(export_artifacts, settings, api_key="")
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    body = json.dumps(make_request(num_agents=2, horizon_s=1.0)).encode() + b" " * 300_000  # past a socket read
    head = (f"POST /v1/forecast HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n").encode()

    def response(sock) -> bytes:  # one response: its head, then Content-Length bytes
        data = b""
        while b"\r\n\r\n" not in data:
            data += sock.recv(65536)
        head_bytes, rest = data.split(b"\r\n\r\n", 1)
        length = int(next(line.split(b":")[1] for line in head_bytes.lower().split(b"\r\n")
                          if line.startswith(b"content-length")))
        while len(rest) < length:
            rest += sock.recv(65536)
        return head_bytes + b"\r\n\r\n" + rest[:length]

    held = [app.state.batcher.admit() for _ in range(settings.max_queue)]
    try:
        deadline = time.monotonic() + 30
        while not server.started:
            assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
            time.sleep(0.05)
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.settimeout(20)
            sock.sendall(head + b"\r\n" + body)
            full = response(sock)
            sock.sendall(head + b"Content-Encoding: gzip\r\n\r\n" + body)
            compressed = response(sock)
            for place in held:
                place.release()
            sock.sendall(head + b"\r\n" + body)
            served = response(sock)
        # A client that waits for "100 Continue" before sending its body: told at once while the queue is full, and
        # never asked for the body (the connection then closes); with a free place, asked for it, and served.
        expecting = head + b"Expect: 100-continue\r\n\r\n"
        held = [app.state.batcher.admit() for _ in range(settings.max_queue)]
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.settimeout(20)
            sock.sendall(expecting)
            refused = response(sock)
            closed = sock.recv(65536)
        for place in held:
            place.release()
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.settimeout(20)
            sock.sendall(expecting)
            interim = sock.recv(65536)
            sock.sendall(body)
            continued = response(sock)
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    finally:
        for place in held:
            place.release()
        server.should_exit = True
        thread.join(10)
        app.state.batcher.close(5)
    assert full.startswith(b"HTTP/1.1 503") and b'"reason":"queue_full"' in full, full[:400]
    assert b"retry-after:" in full.lower() and b"connection: close" not in full.lower()
    assert compressed.startswith(b"HTTP/1.1 415"), compressed[:300]
    assert served.startswith(b"HTTP/1.1 200") and b'"worlds"' in served, served[:300]
    assert refused.startswith(b"HTTP/1.1 503") and b"connection: close" in refused.lower(), refused[:400]
    assert b"100 Continue" not in refused and closed == b""
    assert interim.startswith(b"HTTP/1.1 100 Continue"), interim[:200]
    assert continued.startswith(b"HTTP/1.1 200") and b'"worlds"' in continued, continued[:300]
    assert 'vrd_rejections_total{reason="queue_full"} 2.0' in metrics


def test_featurize_threads_sets_the_size_of_the_featurizing_pool(export_artifacts, monkeypatch):
    """README: ``--featurize-threads N`` is the number of threads that featurize. N tasks on the server's featurizing
    pool all run at once (each waits at a barrier of N, which a smaller pool never opens), and never more than N."""
    import serve.app
    import serve.lifecycle
    from serve.__main__ import main

    pools = []

    class RecordingPool(ThreadPoolExecutor):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            pools.append(self)

    class Server:
        def __init__(self, config, lifecycle, shutdown_delay_s):
            self.app = config.app

        def run(self):
            self.app.state.batcher.close(5)  # served nothing

    monkeypatch.setattr(serve.app, "ThreadPoolExecutor", RecordingPool)
    monkeypatch.setattr(serve.lifecycle, "DrainingServer", Server)
    monkeypatch.setenv("VRD_WARMUP", "off")
    monkeypatch.setenv("VRD_FEATURIZE_PROCESSES", "0")
    threads = 3
    main(["--artifacts", str(export_artifacts), "--featurize-threads", str(threads)])
    [pool] = [p for p in pools if p._thread_name_prefix == "vrd-featurize"]
    barrier, lock, running, most = threading.Barrier(threads, timeout=2.0), threading.Lock(), [0], [0]

    def task():
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        barrier.wait()  # raises BrokenBarrierError after 2 s unless `threads` tasks run at once
        time.sleep(0.05)
        with lock:
            running[0] -= 1

    try:
        for future in [pool.submit(task) for _ in range(2 * threads)]:
            future.result()
    finally:
        pool.shutdown(wait=True)
    assert most[0] == threads
