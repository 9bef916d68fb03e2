"""The forecast service: FastAPI over onnxruntime on CPU (torch is never imported here).

``create_app(artifacts_dir, settings)`` loads and checks the artifacts at once (a bad artifact set raises here, so
the server never starts half-working). For ``uvicorn serve.app:create_app --factory`` the folder comes from the
``VRD_ARTIFACTS`` environment variable.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import re
import sys
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Annotated

import numpy as np
import orjson
from fastapi import FastAPI, File, Form, HTTPException, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from pydantic import TypeAdapter, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from datamodules.json_text import without_bom
from serve.admission import ArrivalAdmission, ByteBudget, Gate, Reason, Rejected, is_identity_coding
from serve.auth import ApiKeyMiddleware, load_api_key
from serve.batching import Batcher, BatchSettings, ForecastJob
from serve.featurize import (
    MapArrays,
    RequestError,
    as_request_error,
    map_lines,
    plan_to_scene,
    trajectories_to_request_frame,
    tracks_to_scene,
)
from serve.featurize_pool import (
    FeaturizePool,
    Refused,
    RequestLimits,
    body_errors,
    check_ego_plan,
    check_forecast_options,
    check_scene_options,
    check_unique_keys,
    repeated_key_error,
)
from serve.lifecycle import Lifecycle
from serve.metrics import Metrics
from serve.runtime import ArtifactError, InputSettings, Runtime, encoder_inputs, observable_steps
from serve.scene_view import scene_view
from serve.schemas import (
    MAX_COORDINATE_M,
    Av2ForecastResponse,
    ErrorBody,
    ForecastRequest,
    ForecastResponse,
    ObserveRequest,
    SessionCreate,
    SessionCreated,
    ValidationErrorBody,
    check_near_ego,
    first_unphysical_row,
)
from serve.sessions import WINDOW_ROW_BYTES, SessionNotFound, SessionStore, window_bytes

ARTIFACTS_ENV = "VRD_ARTIFACTS"
log = logging.getLogger("serve")
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
#: An AV2 upload's distinct tracks, per agent allowed (``max_agents``). Tracks outside the observation window are
#: not agents but take a 110-step row of the track grid each; a real scenario has tens of tracks.
MAX_TRACKS_PER_AGENT = 4
#: The browser viewer (``GET /``): static files only, and a policy that keeps the page on this host.
STATIC_DIR = Path(__file__).resolve().parent / "static"
#: The routes whose every check of the request but its headers' comes after the queue (the body is parsed when
#: featurized) and that record nothing when refused: a request to one of them that arrives while the queue is full
#: gets its 503 before its body is read (:class:`serve.admission.ArrivalAdmission`). The AV2 route checks its form's
#: fields before the queue (a 422 that no retry cures comes first), and a session's frame is recorded even when it
#: is refused, so those two read their bodies first.
ARRIVAL_ADMISSION_ROUTES = frozenset({"/v1/forecast", "/v1/sessions"})
VIEWER_HEADERS = {"Content-Security-Policy": "default-src 'self'; img-src 'self' data:; base-uri 'none'; form-action 'none'"}
#: ``ego_plan`` exactly as the JSON route declares it, for the AV2 route's form field.
_EGO_PLAN_FIELD = ForecastRequest.model_fields["ego_plan"]
_EGO_PLAN = TypeAdapter(Annotated[_EGO_PLAN_FIELD.annotation, _EGO_PLAN_FIELD])
#: The AV2 route's ``ego_plan`` field, at most (JSON text): 60 points of 17-digit numbers are about 2.5 KB, and
#: within this bound the field parses in well under a millisecond on the event loop.
MAX_EGO_PLAN_CHARS = 64 * 1024
#: A form field that is not a file, at most (bytes; Starlette's default part limit): the AV2 route's are a number, a
#: flag and a plan of a few KB.
MAX_FORM_FIELD_BYTES = 1024 * 1024
_FORM_TYPES = ("multipart/form-data", "application/x-www-form-urlencoded")


#: The bodies of all requests in flight, at most, by default (bytes): 8 bodies of the 8 MiB limit, or about 300 of a
#: 64-agent request (199 KB).
DEFAULT_BODY_BYTES_IN_FLIGHT = 64 * 1024 * 1024
#: How a boolean ``VRD_<NAME>`` may be spelled (any case).
_TRUE_WORDS, _FALSE_WORDS = ("1", "true", "yes", "on"), ("0", "false", "no", "off")
#: Each numeric setting's lower bound and whether the bound itself is allowed (the others are booleans). Past them
#: the server would start and then refuse or fail every request (a queue timeout of 0 answers every request 503; a
#: session TTL of 0 expires every session at once), or it would fail half-built (no featurizing thread).
_LOWER_BOUNDS = {
    "max_agents": (1, True), "max_polylines": (0, True), "max_body_bytes": (1, True),
    "intra_op_threads": (0, True), "inter_op_threads": (0, True),  # 0: onnxruntime's default, all cores
    "max_batch_size": (1, True), "max_batch_wait_ms": (0, True), "max_queue": (1, True), "queue_timeout_ms": (0, False),
    "max_sessions": (1, True), "max_session_bytes": (0, True), "session_ttl_s": (0, False),
    "drain_timeout_s": (0, True), "featurize_threads": (1, True), "featurize_processes": (0, True),
    "max_uploads": (1, True), "body_timeout_s": (0, False), "max_body_bytes_in_flight": (0, True),
}


class SettingError(ValueError):
    """A setting outside its bounds: its ``name``, ``value`` and the ``constraint`` it breaks."""

    def __init__(self, name: str, value, constraint: str):
        super().__init__(f"{name} is {value!r}; it must be {constraint}")
        self.name, self.value, self.constraint = name, value, constraint


@dataclass
class Settings:
    """Limits and runtime options; each can be set by an environment variable ``VRD_<NAME upper-cased>``."""

    max_agents: int = 256
    max_polylines: int = 1024
    max_body_bytes: int = 8 * 1024 * 1024
    intra_op_threads: int = 1
    inter_op_threads: int = 1
    #: Let idle intra-op threads spin between nodes (with more than one thread): less wake-up time per node, at
    #: the cost of a busy core (see :class:`serve.runtime.Runtime`).
    allow_spinning: bool = False
    warmup: bool = True
    #: Dynamic batching and admission (see :mod:`serve.batching`); ``max_batch_size = 1`` turns batching off.
    max_batch_size: int = BatchSettings.max_batch_size
    max_batch_wait_ms: float = BatchSettings.max_batch_wait_ms
    max_queue: int = BatchSettings.max_queue
    queue_timeout_ms: float = BatchSettings.queue_timeout_ms
    #: Bodies on their way in: at most ``max_uploads`` requests receive their bodies, or hold them before they are
    #: queued, at once (more get 503 ``too_many_uploads``), and each body must arrive within ``body_timeout_s`` of
    #: the request (else 408). The queue timeout counts from the body's arrival: a slow link costs its own time, not
    #: a place in the queue, and a client that never finishes its body holds an upload place for this long at most.
    #: The bodies held before the queue take at most ``max_uploads`` x ``max_body_bytes`` (256 MiB by default), and
    #: the queue and the batch hold theirs too (a request's body is held until it is answered): so the bodies of all
    #: requests in flight are also held to ``max_body_bytes_in_flight`` together (by each one's Content-Length, or a
    #: chunked one's bytes so far; past it, 503 ``upload_memory_full``): 0 is :data:`DEFAULT_BODY_BYTES_IN_FLIGHT`,
    #: or ``max_body_bytes`` if larger (see :attr:`body_bytes_budget`); any other value is at least ``max_body_bytes``.
    max_uploads: int = 32
    body_timeout_s: float = 10.0
    max_body_bytes_in_flight: int = 0
    #: Streaming sessions (see :mod:`serve.sessions`): how many may be open, the bytes their maps' arrays and their
    #: windows at their most may hold together, and the idle time before one expires. A window at its most is 40
    #: frames of ``max_agents`` agents, 57 bytes each: 583,680 bytes at 256 agents, 143 MiB for 256 sessions. A real
    #: AV2 map's arrays are a fifth of its JSON (19 KB of 100 KB), but a body of short numbers (``[0,0],``: 6 bytes a
    #: point, 24 as float64 x, y, z) is a quarter of them: an 8 MiB body (the limit) can hold 32 MiB, so the
    #: default fits 15 of those with their windows, or 256 sessions (``max_sessions``) of real maps.
    max_sessions: int = 256
    max_session_bytes: int = 512 * 1024 * 1024
    session_ttl_s: float = 60.0
    #: Graceful shutdown: how long admitted requests may take to finish.
    drain_timeout_s: float = 30.0
    #: Threads that featurize AV2 uploads and session frames. That work is Python under the GIL, so more threads only
    #: interleave it: with one, requests are featurized in arrival order while the batch worker runs the graphs.
    featurize_threads: int = 1
    #: Processes that parse and featurize ``POST /v1/forecast`` bodies, off the server's GIL (0: on the thread
    #: above). One is right on a small machine: it takes a core of its own while the graphs run on the other.
    featurize_processes: int = 1
    #: Serve the interactive API docs (``/docs``, Swagger UI; ``/redoc``). Off by default: their pages load scripts
    #: from a CDN, which a deployment without internet cannot reach. ``/openapi.json`` is always served.
    docs: bool = False

    def __post_init__(self):
        kinds = {f.name: type(f.default) for f in fields(self)}
        for name, (low, inclusive) in _LOWER_BOUNDS.items():
            value = getattr(self, name)
            finite = not isinstance(value, float) or math.isfinite(value)
            if not (finite and (value >= low if inclusive else value > low)):  # NaN fails both comparisons
                kind = "a finite number " if kinds[name] is float else ""
                raise SettingError(name, value, f"{kind}{'at least' if inclusive else 'above'} {low}")
        if 0 < self.max_body_bytes_in_flight < self.max_body_bytes:  # a body of the size limit would never be read
            raise SettingError("max_body_bytes_in_flight", self.max_body_bytes_in_flight,
                               f"0 (the default budget) or at least max_body_bytes ({self.max_body_bytes}): a body of "
                               "the size limit must fit")

    @property
    def body_bytes_budget(self) -> int:
        """The bytes the bodies of all requests in flight may hold together (``max_body_bytes_in_flight``; for 0,
        :data:`DEFAULT_BODY_BYTES_IN_FLIGHT` or ``max_body_bytes`` if larger, so that raising the body limit alone
        never leaves a budget below it)."""
        return self.max_body_bytes_in_flight or max(DEFAULT_BODY_BYTES_IN_FLIGHT, self.max_body_bytes)

    def effective(self) -> dict:
        """The settings as the server applies them (its start-up log line): ``max_body_bytes_in_flight`` is the budget
        the bodies are held to (:attr:`body_bytes_budget`), not the 0 that stands for the default (the log said 0)."""
        return {**asdict(self), "max_body_bytes_in_flight": self.body_bytes_budget}

    def batch_settings(self) -> BatchSettings:
        return BatchSettings(self.max_batch_size, self.max_batch_wait_ms, self.max_queue, self.queue_timeout_ms)

    @classmethod
    def from_env(cls, environ=None) -> "Settings":
        """The defaults, with each ``VRD_<NAME>`` that is set.

        Raises
        ------
        ValueError
            If a variable's value is not of its setting's kind or outside its bounds, naming the variable and the
            value.
        """
        environ = os.environ if environ is None else environ
        values = {}
        for f in fields(cls):
            name = f"VRD_{f.name.upper()}"
            raw = environ.get(name)
            if raw is None:
                continue
            kind = type(f.default)
            word = raw.strip().lower()
            if kind is bool and word not in _TRUE_WORDS + _FALSE_WORDS:
                raise ValueError(f"${name} is {raw!r}: not a boolean ({', '.join(_TRUE_WORDS + _FALSE_WORDS)})")
            try:
                values[f.name] = word in _TRUE_WORDS if kind is bool else kind(raw)
            except ValueError:
                raise ValueError(f"${name} is {raw!r}: not {'an integer' if kind is int else 'a number'}") from None
        try:
            return cls(**values)
        except SettingError as error:
            raise ValueError(f"$VRD_{error.name.upper()} is {environ[f'VRD_{error.name.upper()}']!r}; it must be "
                             f"{error.constraint}") from None


class FastJSONResponse(JSONResponse):
    """JSON by orjson: a forecast's thousands of floats serialize in a fraction of the standard library's time."""

    def render(self, content) -> bytes:
        return orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)


# --- middleware ----------------------------------------------------------------------------------------------------
class BodyTimeout(Exception):
    """The body did not arrive within ``body_timeout_s`` of the request: a 408 (the client's link, not the server's
    load), and the connection is closed, since the rest of the body may still be on its way."""

    def __init__(self, timeout_s: float):
        super().__init__(f"the request body did not arrive within the body timeout of {timeout_s:g} s")
        self.message = str(self)

    def response(self) -> JSONResponse:
        return JSONResponse(status_code=408, content={"detail": self.message, "reason": "body_timeout"},
                            headers={"Connection": "close"})


class ClientClosed(Exception):
    """The client closed the connection before its body arrived (a car that lost its link): logged and counted as
    499, nginx's status for it, rather than a 500 with a traceback. Nobody receives the answer."""

    def response(self) -> JSONResponse:
        return JSONResponse(status_code=499, content={"detail": "the client closed the connection before its body "
                                                                "arrived", "reason": "client_closed"})


class _BodyTooLarge(HTTPException):
    def __init__(self, limit: int):
        super().__init__(status_code=413, detail=f"request body exceeds the limit of {limit} bytes")


async def _send_json(send, status: int, payload: dict, headers: list | None = None) -> None:
    body = json.dumps(payload).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
            + (headers or []),
        }
    )
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    """Pure ASGI: the body size limit, by Content-Length (a 413, or a 400 for a bad one) and by the streamed size,
    and the ``budget`` of bytes that the bodies of all requests in flight may hold together.

    A request's body is charged to the budget once the app starts reading it (a route that answers from its path
    alone, or a request without a body, costs nothing): its Content-Length at once, or a chunked body as it streams
    in; past the budget, a 503 ``upload_memory_full`` before the rest is read. Its bytes are given back once the
    request has been answered: the body is held until then (queued, featurized, a form's files read from it), so
    the per-upload bounds alone (``max_uploads`` bodies of ``max_body_bytes`` before the queue, and those queued
    and in a batch) let the bodies reach hundreds of MB.

    Inside the API key's middleware: a client without the key gets its 401 before any of its body is read or
    its Content-Length judged (a 9 MB body from anyone once got a 413, the server's limit told to a stranger)."""

    def __init__(self, app, max_body_bytes: int, budget: ByteBudget | None = None):
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.budget = budget

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.max_body_bytes
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            code = 413 if length.isdigit() else 400
            detail = f"request body exceeds the limit of {limit} bytes" if code == 413 else "bad Content-Length"
            return await _send_json(send, code, {"detail": detail})
        received, started = 0, False
        declared = int(length) if length is not None else 0
        account = self.budget.account() if self.budget is not None else None

        async def limited_receive():
            nonlocal received
            if account is not None:
                account.grow_to(declared)  # the whole declared body, before any of it is read
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise _BodyTooLarge(limit)
                if account is not None:
                    account.grow_to(received)  # a chunked body, as it streams in
            return message

        async def send_watched(message):
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, send_watched)
        except _BodyTooLarge as error:
            if started:
                raise
            await _send_json(send, 413, {"detail": error.detail})
        except Rejected as error:  # the budget's, where no handler of the app answered it
            if started:
                raise
            await error.response()(scope, receive, send)
        finally:
            if account is not None:
                account.release()


class ServiceMiddleware:
    """Pure ASGI, the outermost: request ids, the arrival time (``arrived``, monotonic: the body timeout counts from
    it), one JSON log line each, and the request metrics (by route template and status, in flight). ``routes``: the
    app's routes, by which a request answered before routing (a 413 by its Content-Length, the API key's 401) is
    counted under its route too."""

    def __init__(self, app, metrics: Metrics | None = None, routes=()):
        self.app = app
        self.metrics = metrics
        self.routes = routes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = time.perf_counter()
        request_id = uuid.uuid4().hex[:16]
        scope.setdefault("state", {}).update(request_id=request_id, arrived=time.monotonic())
        # The request as it came, for its route's label: routing a mount (the viewer's /static) moves the scope's
        # root_path past the mount's prefix, and matched against that scope, /static/viewer.js was "unmatched" and
        # /static/ was counted as the viewer's page, "/".
        arrival = dict(scope)
        status = {"code": 500, "started": False}
        id_header = (b"x-request-id", request_id.encode())
        if self.metrics is not None:
            self.metrics.in_flight.inc()

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                message = {**message, "headers": [*message.get("headers", []), id_header]}
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except Exception as error:
            # A fault of the server's: a JSON 500 with the request's id, as every other error (Starlette's own was
            # text/plain without X-Request-ID, so the client had nothing to quote), and what failed in the request's
            # log line. Raised on, so that uvicorn logs the traceback.
            scope["state"].setdefault("log", {})["error"] = f"{type(error).__name__}: {error}"[:1000]
            if not status["started"]:
                await _send_json(send_wrapper, 500, {"detail": f"internal server error (request {request_id}: the "
                                                               "server's log has what failed)"})
            raise
        finally:
            record = {
                "event": "request",
                "request_id": request_id,
                "method": scope.get("method"),
                "path": scope.get("path"),
                "status": status["code"],
                "duration_ms": round((time.perf_counter() - started) * 1e3, 3),
            }
            upload = scope["state"].get("upload")
            if upload is not None:  # a request that ended before it was queued gives its upload place back here
                upload.release()
            record.update(scope["state"].get("log", {}))
            log.info(json.dumps(record))
            if self.metrics is not None:
                self.metrics.in_flight.dec()
                route = getattr(scope.get("route") or _route_of(arrival, self.routes), "path", "unmatched")
                self.metrics.requests.labels(route, str(status["code"])).inc()


def _route_of(scope, routes):
    """The route whose path ``scope`` asks for (with any method: a 405 is counted under its path), or None."""
    return next((route for route in routes if route.matches(scope)[0] is not Match.NONE), None)


class _JsonLineFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        if message.startswith("{"):
            return message[:1] + f'"ts": {record.created:.3f}, "level": "{record.levelname}", ' + message[1:]
        return json.dumps({"ts": round(record.created, 3), "level": record.levelname, "message": message})


def configure_logging(level: int | None = None) -> None:
    """The service's JSON log lines on stderr, at ``level``; None keeps a level set before (``vrd serve
    --log-level``, which :func:`create_app` once reset to INFO), else INFO."""
    if not any(getattr(h, "_vrd_serve", False) for h in log.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_JsonLineFormatter())
        handler._vrd_serve = True  # type: ignore[attr-defined]
        log.addHandler(handler)
    if level is not None or log.level == logging.NOTSET:
        log.setLevel(logging.INFO if level is None else level)
    log.propagate = False


# --- helpers -------------------------------------------------------------------------------------------------------
async def read_body(request: Request) -> bytes:
    """The request's body (Starlette keeps it on the request), received in an upload place.

    The place is held until the request is queued (:func:`admitted` gives it back) or ends, so the bodies held
    before the queue are at most ``max_uploads``. The whole body must arrive within ``body_timeout_s`` of the
    request's arrival; ``request.state.received`` is when it did, from which the queue timeout counts: the upload
    is the client's link, not a wait for the server.

    Raises
    ------
    Rejected
        503 ``too_many_uploads``: ``max_uploads`` requests are receiving or holding their bodies; 503
        ``shutting_down``: the server stopped before the body arrived.
    BodyTimeout
        408: the body did not arrive in time (a slow or stalled client holds its place no longer).
    ClientClosed
        499: the client went away before its body arrived.
    """
    state, app_state = request.state, request.app.state
    if getattr(state, "received", None) is not None:  # read already (BodyReadFirstRoute)
        return await request.body()
    _check_content_encoding(request)
    state.upload = app_state.uploads.enter()
    reading, timeout_s = time.perf_counter(), app_state.settings.body_timeout_s
    try:
        body = await _body_unless_stopped(request, timeout_s - (time.monotonic() - state.arrived),
                                          app_state.lifecycle.receiving_stopped)
    except asyncio.TimeoutError:
        raise BodyTimeout(timeout_s) from None
    except ClientDisconnect:
        raise ClientClosed() from None
    state.received = time.monotonic()
    state.read_s = time.perf_counter() - reading  # a stage of the forecast, observed with the others
    return body


async def _body_unless_stopped(request: Request, timeout_s: float, stopped: asyncio.Future | None) -> bytes:
    """The body within ``timeout_s`` (else :class:`asyncio.TimeoutError`), unless the server stops first: then a
    503 ``shutting_down`` at once, so that a stalled upload does not hold the shutdown up to the body timeout."""
    if stopped is None:  # served without a lifespan (no server stops it)
        return await asyncio.wait_for(request.body(), timeout_s)
    receiving = asyncio.ensure_future(request.body())
    try:
        await asyncio.wait({receiving, stopped}, timeout=max(timeout_s, 0), return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not receiving.done():
            receiving.cancel()
    if receiving.done() and not receiving.cancelled():
        return receiving.result()
    if stopped.done():
        request.app.state.metrics.reject(Reason.SHUTTING_DOWN)
        raise Rejected(Reason.SHUTTING_DOWN, "the server is stopping: the request's body had not arrived", close=True)
    raise asyncio.TimeoutError


def _check_content_encoding(request: Request) -> None:
    """A compressed body is refused with a 415 naming its coding (with ``Accept-Encoding: identity``, as RFC 9110
    asks), before it is read: parsed as it came, a gzip body was a 422 "Invalid JSON ... at line 1 column 1" that
    sent its client looking for a fault in its JSON."""
    coding = request.headers.get("content-encoding", "")
    if not is_identity_coding(coding):
        raise HTTPException(415, f"Content-Encoding {coding.strip().lower()!r} is not accepted: send the body uncompressed",
                            headers={"Accept-Encoding": "identity"})


class BodyReadFirstRoute(APIRoute):
    """A route whose body FastAPI parses (the AV2 route's form) reads it first with :func:`read_body`, so that it
    has the bound of the routes that read their raw body themselves; FastAPI then parses the body kept on the
    request."""

    def get_route_handler(self):
        handler = super().get_route_handler()
        if self.body_field is None:  # no body, or one the route reads itself with read_body
            return handler
        names = tuple(param.alias for param in self.dependant.body_params)

        async def read_then_handle(request: Request):
            await read_body(request)
            await _read_form(request, names)
            return await handler(request)

        return read_then_handle


async def _read_form(request: Request, fields: tuple[str, ...]) -> None:
    """Parse a form body (kept on the request, where FastAPI then finds it) with each field that is not a file held
    to :data:`MAX_FORM_FIELD_BYTES`; a 422 naming the field and the limit. Starlette's own part limit answered a
    bare 400 "Part exceeded maximum size of 1024KB." naming no field; the body's limit bounds a part here. A field
    given more than once is a 422 naming it: FastAPI took the last one, so of two maps one was silently dropped. A
    field not among the route's ``fields`` is a 422 naming it, as an unknown field of a JSON body is: FastAPI
    ignored it, so a misspelt ``num_world`` or ``ego-plan`` was answered as if it had not been sent."""
    if not request.headers.get("content-type", "").lower().startswith(_FORM_TYPES):
        return
    form = await request.form(max_part_size=request.app.state.settings.max_body_bytes)
    names = [name for name, _ in form.multi_items()]
    unknown = next((name for name in names if name not in fields), None)
    if unknown is not None:
        await form.close()
        raise RequestError(("body", unknown), f"not a field of this route; its fields are {', '.join(fields)}")
    for name, value in form.multi_items():
        size = len(value.encode()) if isinstance(value, str) else 0  # a file's size is its route's to bound
        if size > MAX_FORM_FIELD_BYTES:
            await form.close()
            raise RequestError(("body", name), f"{size} bytes; a form field that is not a file is at most "
                                               f"{MAX_FORM_FIELD_BYTES} bytes")
        if names.count(name) > 1:
            await form.close()
            raise RequestError(("body", name), f"given {names.count(name)} times; give each field once")


def _error(loc: tuple, message: str, status: int = 422) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": [{"loc": list(loc), "msg": message, "type": "value_error"}]})


def _model_summary(runtime: Runtime) -> dict:
    m = runtime.manifest
    return {
        "name": m.get("model", "VRD"),
        "dt_s": runtime.dt_s,
        "horizon_s": runtime.horizon_s,
        "num_targets": runtime.num_targets,
        "version": m.get("versions", {}).get("vrd_lightning"),
        "encoder_sha256": m["graphs"]["encoder"]["sha256"],
        "rssm_step_sha256": m["graphs"]["rssm_step"]["sha256"],
        # The graphs' arithmetic, with a reduced precision's validation against fp32 (vrd export --precision).
        "precision": m.get("precision", {"name": "fp32"}),
        "fused_dream": runtime.fused,
    }


def _ego_plan_field(raw: str | None) -> list | None:
    """The AV2 route's ``ego_plan`` form field (JSON text) validated as the JSON route's field; 422 naming it.

    Parsed on the event loop, before the request is queued, so it is held to :data:`MAX_EGO_PLAN_CHARS` first: an
    8 MB field once held every other request and probe for about half a second."""
    raw = without_bom(raw or "")  # JSON text, read as a JSON body is
    if not raw.strip():
        return None
    if len(raw) > MAX_EGO_PLAN_CHARS:
        raise RequestError(("body", "ego_plan"), f"{len(raw)} characters; at most {MAX_EGO_PLAN_CHARS} (a plan of "
                                                 "the model's horizon, each number at full precision, is a few KB)")
    try:
        plan = _EGO_PLAN.validate_json(raw)
    except ValidationError as error:
        first = error.errors(include_url=False)[0]
        where = "".join(f"[{p}]" for p in first.get("loc", ()))
        raise RequestError(("body", "ego_plan"), f"{where or 'value'}: {first['msg']}") from None
    return plan


def _worlds(positions: np.ndarray, probabilities: np.ndarray, scene, rows: np.ndarray, scored=None) -> list[dict]:
    """(K, A, H, 2) scene-frame positions -> the response's worlds (request frame) for agent ``rows``."""
    xy = trajectories_to_request_frame(positions[:, rows], scene)
    ids = [str(scene.track_ids[r]) for r in rows]
    worlds = []
    for k in range(xy.shape[0]):
        agents = []
        for j, agent_id in enumerate(ids):
            entry = {"id": agent_id, "trajectory": xy[k, j]}  # (H, 2) float64: orjson writes the array itself
            if scored is not None:
                entry["scored"] = bool(scored[j])
            agents.append(entry)
        worlds.append({"probability": float(probabilities[k]), "agents": agents})
    return worlds


def _request_body_schema(model_name: str) -> dict:
    """The OpenAPI request body of a route that parses its raw body itself (see :func:`_add_request_schemas`)."""
    return {
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{model_name}"}}},
        }
    }


def _add_request_schemas(app: FastAPI, *models) -> None:
    """Put the request models (and the error bodies of :func:`_responses`) and their parts into the OpenAPI components
    (see :func:`_request_body_schema`)."""
    base = app.openapi

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        schema = base()
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in models:
            request = model.model_json_schema(ref_template="#/components/schemas/{model}")
            components.update(request.pop("$defs", {}))
            components[model.__name__] = request
        return schema

    app.openapi = openapi


def _observed_tracks(tracks, inputs: InputSettings):
    """``tracks`` without the history rows older than the model observed in training (INTERACTION's cases: 1 s), as
    :func:`serve.featurize.tracks_to_scene` reads a JSON request: an agent seen only before them is no agent of the
    scene, and its older rows are no history. The future rows are kept (they decide the scored agents)."""
    from datamodules.av2_extractor import PRESENT_INDEX

    if inputs.observed_history_steps >= PRESENT_INDEX + 1:
        return tracks
    future = np.ones(tracks.valid.shape[1] - PRESENT_INDEX - 1, dtype=bool)
    observable = np.r_[observable_steps(PRESENT_INDEX + 1, inputs.observed_history_steps), future]
    return replace(tracks, valid=tracks.valid & observable)


def _scene_from_av2_upload(parquet_bytes: bytes, map_bytes: bytes, inputs: InputSettings, max_agents: int = 256):
    """Run the AV2 extractor (datamodules.av2_extractor) on an uploaded scenario, with the manifest's input
    settings (those of the DataModule the model was trained with): the scene and the parquet's tracks; DataError on
    bad input. A parquet of more rows than ``max_agents`` full tracks is refused before it is read, one of more than
    ``MAX_TRACKS_PER_AGENT * max_agents`` tracks before its grid is built, and one of more than ``max_agents`` agents
    before its scene is built: the worst upload within the bounds costs what ``max_agents`` whole tracks cost."""
    from datamodules.av2_extractor import EMPTY_MAP_JSON, NUM_STEPS, extract_scenario, observed_in_window, read_tracks
    from datamodules.errors import DataError
    from datamodules.scene import MAP_RULE_AV2_NEARBY

    with tempfile.TemporaryDirectory(prefix="vrd-av2-") as tmp:
        staging = Path(tmp) / "upload.parquet"
        staging.write_bytes(parquet_bytes)
        tracks = read_tracks(staging, max_rows=max_agents * NUM_STEPS, max_tracks=MAX_TRACKS_PER_AGENT * max_agents)
        observed = _observed_tracks(tracks, inputs)
        num_agents = int(observed_in_window(observed.valid, inputs.num_history_steps).sum())
        if num_agents > max_agents:  # the limit _av2_scene holds the scene to, before the scene is built
            raise DataError("scenario", f"{num_agents} tracks; at most {max_agents}")
        scenario_id = tracks.scenario_id
        if not _SAFE_ID.match(scenario_id) or scenario_id in (".", ".."):
            raise DataError("scenario", f"scenario_id {scenario_id!r} is not a plain identifier")
        folder = Path(tmp) / scenario_id
        folder.mkdir()
        staging.rename(folder / f"scenario_{scenario_id}.parquet")
        # A model trained without maps (use_map false) had scenes without polylines: the extractor gets no map. One
        # of another map rule than AV2's gets the map as POST /v1/forecast featurizes it (_with_request_map). A
        # byte-order mark before the map's JSON is ignored by the extractor, as by a JSON body's parser (without_bom).
        av2_rule = inputs.map_rule == MAP_RULE_AV2_NEARBY
        (folder / f"log_map_archive_{scenario_id}.json").write_bytes(map_bytes if inputs.use_map and av2_rule
                                                                     else EMPTY_MAP_JSON)
        scene = extract_scenario(
            folder,
            num_history_steps=inputs.num_history_steps,
            map_radius_m=inputs.map_radius_m,
            max_polyline_points=inputs.max_polyline_points,
            include_lane_boundaries=inputs.include_lane_boundaries,
            include_drivable_area=False,  # for the off-road metric only; padded, it can cost GBs (see the docstring)
            tracks=observed,  # read above, with the bounds; not a second time
        )
    if inputs.use_map and not av2_rule:
        scene = _with_request_map(scene, map_bytes, inputs)
    return scene, tracks


def _with_request_map(scene, map_bytes: bytes, inputs: InputSettings):
    """``scene`` with the uploaded AV2 map featurized as ``POST /v1/forecast`` featurizes it for a model of another
    map rule than AV2's (:func:`serve.featurize.map_lines`, on the lanes by their boundaries and the crossings by
    their edges, as :func:`serve.client.av2_request` sends them): both routes give one scenario one answer, by the
    manifest's rule (the upload featurized every model's map by AV2's). DataError naming the map on bad input."""
    from datamodules.av2_extractor import MapContentError, map_json_problem
    from datamodules.errors import DataError
    from datamodules.scene import crop_and_split_polylines
    from serve.client import av2_map_lanes

    try:
        vector_data = orjson.loads(without_bom(map_bytes))
    except orjson.JSONDecodeError as error:
        raise DataError("map", f"not JSON: {error}") from None
    found = map_json_problem(vector_data, as_av2_reads=False)  # what the AV2 rule's path locates, located here too
    if found is not None:
        raise MapContentError("map", *found)
    try:
        lanes, crosswalks = av2_map_lanes(vector_data)
        source = MapArrays.of(SessionCreate.model_validate({"lanes": lanes, "crosswalks": crosswalks}))
    except (ValueError, KeyError, TypeError, AttributeError) as error:  # a ValidationError is a ValueError
        reason = str(error).splitlines()[0]
        raise DataError("map", f"not an AV2 map: {type(error).__name__}: {reason}") from None
    polylines, types = map_lines(source, scene.origin, inputs)
    points, mask, kinds = crop_and_split_polylines(polylines, types, scene.origin, scene.rotation, inputs.map_radius_m,
                                                   inputs.max_polyline_points)
    return replace(scene, map_points=points, map_point_mask=mask, map_type=kinds)


def _check_av2_bounds(tracks, scene) -> None:
    """The JSON route's physical bounds on an AV2 upload: every observed row of the parquet (the history rows that
    :func:`serve.client.av2_request` would send), and the scene's map points; a 422 naming the track and timestep."""
    from datamodules.av2_extractor import EGO_TRACK_ID, PRESENT_INDEX, STATE_COLUMNS
    from datamodules.scene import to_dataset_frame

    ego = int(np.flatnonzero(tracks.track_ids == EGO_TRACK_ID)[0])  # extract_scenario has checked it is there
    track, step = np.nonzero(tracks.valid[:, : PRESENT_INDEX + 1])
    found = first_unphysical_row(tracks.states[track, step], tracks.states[ego, PRESENT_INDEX, :2], STATE_COLUMNS)
    if found is not None:
        i, problem = found.row, found.problem
        where = f"track {str(tracks.track_ids[track[i]])!r} at timestep {step[i]}"
        raise RequestError(("body", "scenario"), f"{where}: {problem}")
    points = to_dataset_frame(scene.map_points[scene.map_point_mask].astype(np.float64), scene.origin, scene.rotation)
    if not (np.abs(points) <= MAX_COORDINATE_M).all():  # False for NaN too
        raise RequestError(("body", "map"), f"a map point near the ego is not finite or beyond +-{MAX_COORDINATE_M:g} m")


# --- the app -------------------------------------------------------------------------------------------------------
def _responses(*statuses: int) -> dict:
    """OpenAPI ``responses`` for the error statuses a route can answer, and the router's 405, which every path
    answers to a method it does not serve. Every error is JSON, also on a route whose answer is not (``/metrics``):
    the bodies are named here rather than as FastAPI's ``model``, which takes the route's media type (the models are
    in the components by :func:`_add_request_schemas`)."""
    described = {
        400: "malformed request (bad Content-Length or multipart data)",
        401: "missing or wrong API key (when the server has one)",
        404: "unknown or expired session",
        405: "this path does not serve that method; the Allow header lists those it does",
        408: "the request body did not arrive within the body timeout (reason body_timeout); the connection is closed",
        413: "request body over the size limit",
        415: "a compressed body (Content-Encoding other than identity); send it uncompressed",
        422: "invalid input; each problem names its field",
        503: "not admitted now (too many uploads, upload memory full, queue full, queue timeout, shutting down, "
             "too many sessions, session memory full); "
             "see Retry-After",
    }
    return {
        code: {"description": described[code], "content": {"application/json": {"schema": {
            "$ref": f"#/components/schemas/{(ValidationErrorBody if code == 422 else ErrorBody).__name__}"}}}}
        for code in sorted({*statuses, 405})
    }


#: What every non-probe route can answer besides its own statuses (the middleware's 400/413, the API key's 401).
_COMMON = (400, 401, 413)
#: What every route that reads a body can answer besides (the body timeout's 408, a compressed body's 415; its 503s
#: are the route's own).
_UPLOAD = (408, 415)


def load_runtime(artifacts_dir: str | Path, settings: Settings) -> Runtime:
    """The artifacts' graphs in onnxruntime, checked (manifest, files, sha256, inputs and outputs) and, with
    ``settings.warmup``, run once on a tiny scene.

    Raises
    ------
    ArtifactError
        If the artifacts cannot be served (see :class:`serve.runtime.Runtime` and :func:`_warmup`).
    SettingError
        If ``max_session_bytes`` cannot hold one session's window for these artifacts' history steps.
    """
    runtime = Runtime(artifacts_dir, settings.intra_op_threads, settings.inter_op_threads,
                      allow_spinning=settings.allow_spinning)
    steps = runtime.inputs.num_history_steps
    window = window_bytes(steps, settings.max_agents)
    if settings.max_session_bytes < window:  # no session could ever open
        raise SettingError("max_session_bytes", settings.max_session_bytes,
                           f"at least one session's window at its most ({steps} frames of max_agents "
                           f"{settings.max_agents}, {WINDOW_ROW_BYTES} bytes each: {window})")
    if settings.warmup:
        _warmup(runtime)
    return runtime


def create_app(
    artifacts_dir: str | Path | None = None, settings: Settings | None = None, api_key: str | None = None
) -> FastAPI:
    """Build the service; raises :class:`ArtifactError` at once when the artifacts cannot be served.

    ``api_key``: required as ``Authorization: Bearer <key>`` on every route but ``/livez``, ``/readyz`` and the
    viewer's page and files (:data:`serve.auth.OPEN_PATHS`); by
    default read from ``$VRD_API_KEY`` (none: no key is asked for).
    """
    settings = settings or Settings.from_env()
    artifacts_dir = artifacts_dir or os.environ.get(ARTIFACTS_ENV)
    if not artifacts_dir:
        raise ArtifactError(f"no artifacts folder: pass artifacts_dir or set {ARTIFACTS_ENV}")
    api_key = api_key if api_key is not None else load_api_key()
    configure_logging()
    runtime = load_runtime(artifacts_dir, settings)
    if settings.warmup:
        try:  # the AV2 route's readers, imported now rather than on its first request (~2 s)
            import av2.map.map_api  # noqa: F401

            import datamodules.av2_extractor  # noqa: F401
        except ImportError:
            pass
    summary = _model_summary(runtime)
    lifecycle = Lifecycle()
    metrics = Metrics()
    sessions = SessionStore(settings.max_sessions, settings.session_ttl_s, runtime.inputs.num_history_steps,
                            settings.max_agents, on_reject=metrics.reject, max_bytes=settings.max_session_bytes)
    batcher = Batcher(runtime, settings.batch_settings(), on_batch=metrics.observe_batch, on_reject=metrics.reject)
    uploads = Gate(settings.max_uploads, Reason.TOO_MANY_UPLOADS,
                   f"{settings.max_uploads} requests are sending their bodies, the most this server receives at once",
                   on_reject=metrics.reject)
    body_budget = ByteBudget(settings.body_bytes_budget, Reason.UPLOAD_MEMORY_FULL, on_reject=metrics.reject)
    metrics.body_bytes.set_function(lambda: body_budget.nbytes)
    metrics.queue_depth.set_function(lambda: batcher.queue_depth)
    metrics.sessions_open.set_function(lambda: len(sessions))
    metrics.session_bytes.set_function(lambda: sessions.nbytes)
    batcher.start()  # the only thread that runs the graphs from here on
    cpu_pool = ThreadPoolExecutor(settings.featurize_threads, thread_name_prefix="vrd-featurize")
    limits = RequestLimits.of(runtime, settings)
    featurizer = FeaturizePool(settings.featurize_processes, limits, cpu_pool)

    def refusal(refused: Refused) -> Exception:
        """The exception a request refused by the featurizer is answered with."""
        if refused.kind == "invalid":
            return RequestValidationError(refused.errors)
        if refused.kind == "late":
            return batcher.late(refused.waited_s)
        return RequestError(refused.loc, refused.message)

    async def on_cpu(request: Request, function, *args):
        """Run request parsing or featurizing on the bounded pool, off the event loop; the wait for the pool is added
        to the request's ``featurize_wait`` (a frame waits twice: to be parsed, then featurized)."""
        submitted, began = time.perf_counter(), []

        def timed():
            began.append(time.perf_counter())
            return function(*args)

        try:
            return await asyncio.get_running_loop().run_in_executor(cpu_pool, timed)
        finally:
            if began:
                request.state.featurize_wait_s = getattr(request.state, "featurize_wait_s", 0.0) + began[0] - submitted

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        lifecycle.ready = True
        lifecycle.bind(asyncio.get_running_loop())
        yield
        lifecycle.begin_shutdown()
        lifecycle.stop_receiving()  # a server without DrainingServer's shutdown
        drained = await run_in_threadpool(batcher.close, settings.drain_timeout_s)
        featurizer.close()
        cpu_pool.shutdown(wait=False)
        # The open sessions end with the process: their cars must open new ones elsewhere.
        log.info(json.dumps({"event": "stopped", "drained": drained, "sessions_dropped": len(sessions)}))

    app = FastAPI(title="VRD forecast service", version=str(summary["version"]), lifespan=lifespan,
                  docs_url="/docs" if settings.docs else None, redoc_url="/redoc" if settings.docs else None)
    app.router.route_class = BodyReadFirstRoute
    app.state.runtime = runtime
    app.state.settings = settings
    app.state.lifecycle = lifecycle
    app.state.batcher = batcher
    app.state.uploads = uploads
    app.state.featurizer = featurizer
    app.state.sessions = sessions
    app.state.metrics = metrics
    # The last added is the outermost: ids and logs, then the API key, then the body's limit (no body is read,
    # nor its length judged, for a client without the key).
    app.state.body_budget = body_budget
    # The innermost: a request the queue would turn away now is told so before its body is read.
    app.add_middleware(ArrivalAdmission, check=batcher.check_admissible, paths=ARRIVAL_ADMISSION_ROUTES)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes, budget=body_budget)
    if api_key:
        app.add_middleware(ApiKeyMiddleware, api_key=api_key)
    app.add_middleware(ServiceMiddleware, metrics=metrics,
                       routes=app.router.routes)  # the list the routes below are added to
    log.info(json.dumps({"event": "startup", "artifacts": str(artifacts_dir), **summary, "settings": settings.effective(),
                         "api_key": bool(api_key)}))

    @app.exception_handler(RequestError)
    async def _request_error(request: Request, error: RequestError):
        return _error(error.loc, error.message)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, error: RequestValidationError):
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in error.errors()]
        return JSONResponse(status_code=422, content={"detail": errors})

    @app.exception_handler(Rejected)
    async def _rejected(request: Request, error: Rejected):
        return error.response()

    @app.exception_handler(BodyTimeout)
    @app.exception_handler(ClientClosed)
    async def _upload_ended(request: Request, error: BodyTimeout | ClientClosed):
        return error.response()

    @app.exception_handler(SessionNotFound)
    async def _no_session(request: Request, error: SessionNotFound):
        return JSONResponse(status_code=404, content={"detail": error.message})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def viewer():
        return FileResponse(STATIC_DIR / "index.html", headers=VIEWER_HEADERS)

    @app.get("/livez", responses=_responses(400, 413))
    def livez():
        """Liveness: 200 while the process runs."""
        return {"status": "ok"}

    @app.get("/healthz", responses=_responses(*_COMMON))
    def healthz():
        """An alias of ``/livez``."""
        return {"status": "ok"}

    @app.get("/readyz", responses=_responses(400, 413, 503))
    def readyz():
        """Readiness: 200 once the graphs are loaded and warmed (the port opens only then), 503 once shutting down."""
        if not lifecycle.serving:
            reason = Reason.SHUTTING_DOWN if lifecycle.draining else Reason.NOT_READY
            return Rejected(reason, f"not ready: {reason.value.replace('_', ' ')}").response()
        return {"status": "ready"}

    @app.get("/metrics", responses=_responses(*_COMMON), response_class=PlainTextResponse)
    def prometheus_metrics():
        """Prometheus text: requests, stage latencies, in flight, the bytes of their bodies, queue depth, rejections,
        batch sizes, sessions."""
        return Response(metrics.render(), media_type=metrics.content_type)

    @app.get("/v1/model", responses=_responses(*_COMMON))
    def model_info():
        m = runtime.manifest
        return {
            **summary,
            "timestep_s": 0.1,
            "substeps": runtime.substeps,
            "observation_steps": runtime.observation_steps,
            "inputs": m.get("inputs"),
            "agent_types": m.get("agent_types"),
            "polyline_types": m.get("polyline_types"),
            "config": m.get("config"),
            "versions": m.get("versions"),
            "limits": {
                "max_agents": settings.max_agents,
                "max_polylines": settings.max_polylines,
                "max_body_bytes": settings.max_body_bytes,
                "max_num_worlds": runtime.num_targets,
                "max_horizon_s": runtime.horizon_s,
                "max_ego_plan_points": runtime.horizon_steps,
                "max_sessions": settings.max_sessions,
                "max_session_bytes": settings.max_session_bytes,
                "session_ttl_s": settings.session_ttl_s,
            },
        }

    async def run_forecast(scene, horizon_s: float, num_worlds: int, ego_plan, waiting_since: float, ticket):
        """The batch worker's forecast of one scene; a 422 rather than a non-finite answer.

        ``waiting_since`` is when the request's body arrived, moved on by its featurizing time: the queue timeout
        counts waiting, not the upload or the work already done on the request.
        """
        job = ForecastJob(scene, num_worlds, int(round(horizon_s * 10)), None if ego_plan is None else ego_plan[0],
                          arrived=waiting_since, ticket=ticket)
        result = await batcher.run(job)
        if not (np.isfinite(result.trajectories).all() and np.isfinite(result.probabilities).all()):
            raise RequestError(("body",), "the model's forecast for this input is not finite; it is not served "
                               "(check that positions and speeds are physical and in one metric frame)")
        return result

    @contextlib.contextmanager
    def admitted(request: Request):
        """A place in the queue for this request (503 now if none), given back however the request ends; its upload
        place (:func:`read_body`) is given back once it has one."""
        ticket = batcher.admit()
        request.state.upload.release()
        try:
            yield ticket
        finally:
            ticket.release()

    def featurize_av2(parquet_bytes: bytes, map_bytes: bytes, received: float):
        """The AV2 route's files to its scene, on the featurizing thread."""
        # As the JSON route: late requests are turned away before work, and only the featurizing itself is timed.
        batcher.check_deadline(received)
        t0 = time.perf_counter()
        scene = _av2_scene(parquet_bytes, map_bytes, settings, runtime.inputs)
        return scene, time.perf_counter() - t0

    def forecast_response(request: Request, started: float, featurize_s: float, result, scene, rows, body_fields: dict,
                          scored=None) -> JSONResponse:
        worlds = _worlds(result.trajectories, result.probabilities, scene, rows, scored=scored)
        timing_ms = {
            "featurize": round(featurize_s * 1e3, 3),
            **result.timing_ms,
            "total": round((time.perf_counter() - started) * 1e3, 3),
        }
        # Each stage once per forecast answered, whatever waits the route had (the worker observes its own).
        state = request.state
        for stage, seconds in (("read", state.read_s), ("featurize_wait", getattr(state, "featurize_wait_s", 0.0)),
                               ("featurize", featurize_s), ("total", time.perf_counter() - started)):
            metrics.observe_stage(stage, seconds)
        request.scope["state"]["log"] = {
            "agents": scene.num_agents, "polylines": scene.num_polylines, "horizon_s": body_fields["horizon_s"],
            "timing_ms": timing_ms,
        }
        return FastJSONResponse(
            {**body_fields, "timestep_s": 0.1, "worlds": worlds, "model": summary, "timing_ms": timing_ms}
        )

    @app.post("/v1/forecast", response_model=ForecastResponse, openapi_extra=_request_body_schema("ForecastRequest"),
              responses=_responses(*_COMMON, *_UPLOAD, 422, 503))
    async def forecast(request: Request):
        started = time.perf_counter()
        raw = await read_body(request)  # the size limit applies while it streams in, and the body timeout
        received = request.state.received
        # Queued once its body is here: any 422 of a JSON body needs it parsed, the featurizer's work.
        with admitted(request) as ticket:
            body = await featurizer.featurize(raw, received)
            if isinstance(body, Refused):
                raise refusal(body)
            request.state.featurize_wait_s = body.started - received
            featurize_s, scene = body.featurize_s, body.scene
            result = await run_forecast(scene, body.horizon_s, body.num_worlds, body.plan, received + featurize_s,
                                        ticket)
        # The agents observed at the present: the ones the model forecasts (as on the AV2 route).
        # Built here, not behind the featurizing thread's queue: it is short, and the answer is ready.
        return forecast_response(
            request, started, featurize_s, result, scene,
            np.flatnonzero(scene.agent_history_mask[:, -1]), {"scenario_id": body.scenario_id, "horizon_s": body.horizon_s},
        )

    @app.post("/v1/forecast/av2", response_model=Av2ForecastResponse, responses=_responses(*_COMMON, *_UPLOAD, 422, 503))
    async def forecast_av2(
        request: Request,
        scenario: UploadFile = File(..., description="the scenario parquet (scenario_<id>.parquet)"),
        map_file: UploadFile = File(..., alias="map", description="the map JSON (log_map_archive_<id>.json)"),
        horizon_s: float | None = Form(None, description="seconds forecast (default: the model's horizon)"),
        num_worlds: int = Form(1),
        ego_plan: str | None = Form(None, description="JSON [[x, y], ...]: the ego's future at 10 Hz, city frame"),
        include_scene: bool = Form(False, description="add `scene`: the histories, types and map that were read"),
    ):
        """Forecast an AV2 scenario from its parquet and map files. A form field that is not a file is at most
        1048576 bytes (a 422 naming the field)."""
        # The form is already read (BodyReadFirstRoute), within the body timeout. Its own fields are checked before
        # the queue: a 422 that no retry can cure, not a 503 that asks for one. Its files only by featurizing.
        started, received = time.perf_counter(), request.state.received
        horizon_s = runtime.horizon_s if horizon_s is None else horizon_s
        check_forecast_options(runtime, horizon_s, num_worlds, ("body",))
        plan_points = _ego_plan_field(ego_plan)
        check_ego_plan(runtime, plan_points, ("body", "ego_plan"))
        with admitted(request) as ticket:
            parquet_bytes, map_bytes = await scenario.read(), await map_file.read()
            scene, featurize_s = await on_cpu(request, featurize_av2, parquet_bytes, map_bytes, received)
            if plan_points is not None:
                try:  # the JSON route's validator: the plan near the ego's present (the scene's origin)
                    check_near_ego([plan_points], scene.origin, ["ego_plan"])
                except ValueError as error:
                    raise RequestError(("body", "ego_plan"), str(error)) from None
            plan = None if plan_points is None else plan_to_scene(plan_points, scene)
            result = await run_forecast(scene, horizon_s, num_worlds, plan, received + featurize_s, ticket)
        present = np.flatnonzero(scene.agent_history_mask[:, -1])
        fields = {
            "scenario_id": scene.scenario_id,
            "horizon_s": round(horizon_s * 10) / 10,
            "scored_track_ids": [str(t) for t in scene.track_ids[scene.scored_mask]],
            **({"scene": scene_view(scene, present)} if include_scene else {}),
        }
        # Built here, not behind the featurizing thread's queue: it is short, and the answer is ready.
        return forecast_response(
            request, started, featurize_s, result, scene, present, fields, scene.scored_mask[present]
        )

    # --- streaming sessions ----------------------------------------------------------------------------------------
    def prepare_session_map(raw: bytes, received: float):
        batcher.check_deadline(received)  # as every route: no work on a request that waited past its timeout
        body = _parse(SessionCreate, raw)
        map_field = ("body", "lanes")
        if body.av2_map is not None:
            if body.lanes or body.crosswalks:
                raise RequestError(("body", "av2_map"), "give either av2_map or lanes and crosswalks, not both")
            body, map_field = _av2_session_map(body.av2_map), ("body", "av2_map")
        if len(body.lanes) + len(body.crosswalks) > settings.max_polylines:
            raise RequestError(map_field, f"more than {settings.max_polylines} lanes and crosswalks")
        session_map = MapArrays.of(body)
        # It would never fit, however many sessions end: not a 503.
        if session_map.nbytes + sessions.window_bytes > settings.max_session_bytes:
            raise RequestError(map_field, f"the map takes {session_map.nbytes} bytes as arrays, and the session's "
                                          f"window up to {sessions.window_bytes}: more than the "
                                          f"{settings.max_session_bytes} bytes all sessions may hold")
        return session_map

    @app.post("/v1/sessions", status_code=201, response_model=SessionCreated,
              openapi_extra=_request_body_schema("SessionCreate"), responses=_responses(*_COMMON, *_UPLOAD, 422, 503))
    async def create_session(request: Request):
        """Open a session on a map (parsed and prepared once); frames then go to ``/v1/sessions/{id}/observe``."""
        # A place in the queue, as a forecast takes: parsing a map takes the featurizing thread, and requests
        # waiting for it beyond the queue's bound are turned away with a 503 rather than left to wait without end.
        raw = await read_body(request)
        with admitted(request):
            session_map = await on_cpu(request, prepare_session_map, raw, request.state.received)
        session = sessions.create(session_map)
        return JSONResponse(
            status_code=201,
            content={"session_id": session.session_id, "expires_at": round(sessions.wall_expiry(session), 3)},
        )

    def parse_frame(raw: bytes, received: float) -> ObserveRequest:
        """A frame's body, parsed on the featurizing thread: on the event loop, an 8 MB body (tens of thousands of
        agents, refused only once parsed) held every other request and probe for about a second. Parsed as the other
        JSON routes parse: a body that is not JSON (not UTF-8, nested too deep) is a 422 saying why, where FastAPI's
        own body parsing answered 400 "There was an error parsing the body"."""
        batcher.check_deadline(received)  # it waited past its timeout for the thread: not parsed, so not recorded
        return _parse(ObserveRequest, raw)

    @app.post("/v1/sessions/{session_id}/observe", response_model=ForecastResponse,
              openapi_extra=_request_body_schema("ObserveRequest"), responses=_responses(*_COMMON, *_UPLOAD, 404, 422, 503))
    async def observe(request: Request, session_id: str):
        """Append one 10 Hz frame to the session's 4 s window and forecast the agents in it."""
        started = time.perf_counter()
        session = sessions.get(session_id)  # from the path alone: an expired session's car gets its 404 at once
        raw = await read_body(request)
        received = request.state.received
        frame = await on_cpu(request, parse_frame, raw, received)  # in its upload place: the bodies held are bounded
        check_scene_options(limits, frame, len(frame.agents), 0)
        # Recorded before admission, so that a frame answered 503 still counts: the window's rows are 10 Hz ticks,
        # and the car sends the next frame, not this one again. Building its window waits for admission.
        frames = session.record(frame.agents)

        def featurize():
            batcher.check_deadline(received)
            t0 = time.perf_counter()
            window = session.window(frame.agents, frames, session.max_agents)
            _check_window_near_ego(window, len(frame.agents))
            try:
                # The agents of the window that are absent from this frame are context, as in a stateless request.
                scene = tracks_to_scene(session_id, window.agents, window.states, window.valid, session.map_source,
                                        runtime.inputs, max_polylines=settings.max_polylines,
                                        map_loc=("path", "session_id"))  # the map is the session's
                plan = None if frame.ego_plan is None else plan_to_scene(frame.ego_plan, scene)
            except ValueError as error:  # a RequestError names its field; any other is not blamed on one
                raise as_request_error(error, "the frame") from error
            return scene, plan, time.perf_counter() - t0

        with admitted(request) as ticket:
            scene, plan, featurize_s = await on_cpu(request, featurize)
            result = await run_forecast(scene, frame.horizon_s, frame.num_worlds, plan, received + featurize_s, ticket)
        # Built here, not behind the featurizing thread's queue: it is short, and the answer is ready.
        # The frame's agents are the scene's first (every one is observed at the present, so none is left out).
        return forecast_response(
            request, started, featurize_s, result, scene, np.arange(len(frame.agents)),
            {"scenario_id": session_id, "horizon_s": frame.horizon_s},
        )

    @app.delete("/v1/sessions/{session_id}", status_code=204, responses=_responses(*_COMMON, 404))
    def delete_session(session_id: str):
        """End a session."""
        sessions.delete(session_id)
        return Response(status_code=204)

    _add_request_schemas(app, ForecastRequest, SessionCreate, ObserveRequest, ErrorBody, ValidationErrorBody)
    lifecycle.ready = True  # loaded and warmed; from the lifespan's shutdown on, draining fails readiness
    return app


def _parse(model, raw: bytes):
    """pydantic-core parses and validates in one pass: several times faster than json.loads + validation."""
    raw = without_bom(raw)
    try:
        body = model.model_validate_json(raw)
    except ValidationError as error:
        raise RequestValidationError(body_errors(error)) from None
    check_unique_keys(raw, body)  # a repeated key's other values were dropped by the parse
    return body


def _av2_scene(parquet_bytes: bytes, map_bytes: bytes, settings: Settings, inputs: InputSettings):
    """The AV2 upload's scene, with the limits; a 422 naming the part on bad input."""
    from datamodules.av2_extractor import MapContentError
    from datamodules.errors import DataError

    if inputs.use_map:  # (a model without maps reads none) every parser of the map keeps a repeated key's last value
        repeated = repeated_key_error(without_bom(map_bytes), ("body", "map"))
        if repeated is not None:
            raise repeated
    try:
        scene, tracks = _scene_from_av2_upload(parquet_bytes, map_bytes, inputs, settings.max_agents)
    except MapContentError as error:  # located in the map: its section, entry key, field, point and coordinate
        raise RequestError(("body", "map", *error.loc), error.detail) from error
    except DataError as error:
        field = "map" if "log_map_archive" in error.path or "map" in error.problem.lower() else "scenario"
        raise RequestError(("body", field), error.problem) from error
    except (ValueError, KeyError, TypeError, IndexError, AttributeError, OSError) as error:
        # Not a DataError, so neither the parquet nor the map is named: the upload as a whole, saying what failed.
        raise RequestError(("body",), f"cannot read the upload: {type(error).__name__}: {error}") from error
    _check_av2_bounds(tracks, scene)
    if scene.num_agents > settings.max_agents:
        raise RequestError(("body", "scenario"), f"{scene.num_agents} tracks; at most {settings.max_agents}")
    if scene.num_polylines > settings.max_polylines:
        raise RequestError(("body", "map"), f"{scene.num_polylines} polylines; at most {settings.max_polylines}")
    return scene


def _check_window_near_ego(window, num_frame_agents: int) -> None:
    """A session's window held to the bound on a request's history rows (near the ego's present): a 422 naming the
    agent and the frame, as ``POST /v1/forecast`` of the same window would answer. The frame is already recorded, so
    after a jump of the ego (a reset frame), frames are refused until the rows before it have left the window. An
    agent of the window absent from this frame (its first ``num_frame_agents`` agents are the frame's) is named by its
    id's digest, at the session."""
    agent, step = np.nonzero(window.valid)
    found = first_unphysical_row(window.states[agent, step], window.states[window.ego_index, -1, :2])
    if found is not None:
        i, problem = found.row, found.problem
        frames_ago = window.valid.shape[1] - 1 - int(step[i])
        if agent[i] < num_frame_agents:
            raise RequestError(("body", "agents", int(agent[i]), "state"),
                               f"{window.track_ids[agent[i]]!r} {frames_ago} frames ago: {problem}")
        raise RequestError(("path", "session_id"), f"an agent absent from this frame (id digest "
                                                   f"{window.track_ids[agent[i]]}) {frames_ago} frames ago: {problem}")


def _av2_session_map(av2_map: dict) -> SessionCreate:
    """An AV2 map JSON object as a session's lanes (their boundaries) and crosswalks (their edges); a 422 locating
    each bad value in the AV2 map (e.g. ``av2_map.lane_segments.<id>.left_lane_boundary.3.x``)."""
    from datamodules.av2_extractor import map_json_problem
    from serve.client import MapEntryError, av2_map_lanes

    found = map_json_problem(av2_map, as_av2_reads=False)  # the upload route's checks, of what a session reads
    if found is not None:
        raise RequestError(("body", "av2_map", *found[0]), found[1])
    try:
        lanes, crosswalks = av2_map_lanes(av2_map)
    except MapEntryError as error:
        raise RequestError(("body", "av2_map", *error.loc), f"not an AV2 map entry: {error.problem}") from error
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise RequestError(("body", "av2_map"), f"not an AV2 map: {type(error).__name__}: {error}") from error
    try:
        return SessionCreate.model_validate({"lanes": lanes, "crosswalks": crosswalks})
    except ValidationError as error:
        raise RequestValidationError(
            [{**e, "loc": ("body", "av2_map", *_av2_map_loc(e["loc"], av2_map))} for e in body_errors(error)]
        ) from None


#: A session map's field -> the AV2 map JSON's name for it (see :func:`serve.client.av2_map_lanes`).
_AV2_MAP_NAMES = {"lanes": "lane_segments", "crosswalks": "pedestrian_crossings",
                  "left_boundary": "left_lane_boundary", "right_boundary": "right_lane_boundary"}


def _av2_map_loc(loc: tuple, av2_map: dict) -> tuple:
    """The location of a validation error of :func:`serve.client.av2_map_lanes`'s fields (``body``, ``lanes``, 3,
    ``left_boundary``, 7, 0) in the AV2 map it came from (``lane_segments``, <the 4th lane's key>,
    ``left_lane_boundary``, 7, ``x``)."""
    if len(loc) < 3:
        return tuple(loc[1:])
    _, section, index, *rest = loc
    out = [_AV2_MAP_NAMES[section], list(av2_map[_AV2_MAP_NAMES[section]])[index]]
    if rest[:1] == ["edges"] and len(rest) > 1:  # (edge1, edge2) is the tuple ``edges``
        rest = [f"edge{rest[1] + 1}", *rest[2:]]
    if rest:
        out.append(_AV2_MAP_NAMES.get(rest[0], rest[0]))
    out += rest[1:2]  # the point
    out += ["xyz"[c] for c in rest[2:3] if isinstance(c, int)]  # its coordinate
    return tuple(out)


def _warmup(runtime: Runtime) -> None:
    """One tiny forecast at start-up: a graph that loads but cannot run fails here, not on the first request."""
    from datamodules.scene import make_scene, pad_scenes

    steps = runtime.observation_steps
    t = np.arange(steps) * 0.1
    states = np.zeros((2, steps, 5))
    states[0, :, 0], states[0, :, 3] = 5 * t, 5.0
    states[1, :, 0], states[1, :, 1], states[1, :, 3] = 5 * t - 10, 3.5, 5.0
    line = np.stack([np.linspace(-50, 50, 30), np.zeros(30)], axis=1)
    scene = make_scene(
        scenario_id="warmup", track_ids=["ego", "other"], states=states, valid=np.ones((2, steps), bool),
        agent_type=np.zeros(2, np.int64), scored_mask=np.ones(2, bool), ego_index=0, present_index=steps - 1,
        num_history_steps=steps, num_future_steps=0, polylines=[line], polyline_types=[0], has_future=False,
        max_polyline_points=runtime.inputs.max_polyline_points,
    )
    try:
        result = runtime.forecast(encoder_inputs(pad_scenes([scene])), 1)
    except Exception as error:  # onnxruntime's own errors
        raise ArtifactError(f"{runtime.artifacts_dir}: the graphs load but do not run: {error}") from error
    if not np.isfinite(result.trajectories).all():
        raise ArtifactError(f"{runtime.artifacts_dir}: the warm-up forecast is not finite")
