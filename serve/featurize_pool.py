"""Parsing and featurizing JSON forecast requests in processes of their own.

That work is Python. In the server's process it shares one GIL with the event loop and the batch worker's glue, and
under load it slows several-fold there (a 64-agent request: 9 ms alone, 31 ms among 64 clients on two cores in
one measurement). A spawned process runs it on another core instead: the request's bytes go in, the scene's arrays
come out.

What crosses the process boundary is plain data: :class:`Featurized`, or :class:`Refused` saying why a request was
not featurized. Exceptions are not sent across, since not every exception pickles, and one that does not would hide
the request's real error. With ``processes=0`` the same function runs on the caller's thread pool instead.
"""

from __future__ import annotations

import asyncio
import json
import logging
import multiprocessing
import re
import threading
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ValidationError

from datamodules.json_text import without_bom
from datamodules.scene import SceneArrays
from serve.featurize import RequestError, as_request_error, plan_to_scene, request_to_scene
from serve.runtime import InputSettings
from serve.schemas import validate_forecast_json

log = logging.getLogger("serve")


@dataclass(frozen=True)
class RequestLimits:
    """What a request is checked against: the served model's inputs and horizon, and the server's limits."""

    inputs: InputSettings
    horizon_s: float  # the model's horizon
    horizon_steps: int  # at 10 Hz
    num_targets: int  # worlds the model can dream
    max_agents: int
    max_polylines: int
    queue_timeout_ms: float

    @classmethod
    def of(cls, runtime, settings) -> "RequestLimits":
        return cls(runtime.inputs, runtime.horizon_s, runtime.horizon_steps, runtime.num_targets,
                   settings.max_agents, settings.max_polylines, settings.queue_timeout_ms)


@dataclass
class Featurized:
    scenario_id: str | None
    horizon_s: float
    num_worlds: int
    scene: SceneArrays
    plan: np.ndarray | None  # (1, H, 2) scene frame
    started: float  # time.monotonic() when featurizing began (system-wide on Linux: it compares across processes)
    featurize_s: float


@dataclass
class Refused:
    """A request not featurized: ``invalid`` (pydantic's errors, a 422), ``request`` (a 422 at ``loc``) or ``late``
    (past its queue timeout before work began, a 503)."""

    kind: str
    errors: list | None = None
    loc: tuple = ()
    message: str = ""
    waited_s: float = 0.0


def body_errors(error: ValidationError) -> list[dict]:
    """pydantic's errors of a request body, located under ``body`` as FastAPI locates them."""
    return [{**e, "loc": ("body", *e.get("loc", ()))} for e in error.errors(include_url=False, include_context=False)]


#: A JSON string, and the colon after it when it is an object's key (in valid JSON, a quote outside a string always
#: opens one, so the strings are found left to right exactly).
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"[ \t\r\n]*(:?)')


class _RepeatedKey(Exception):
    def __init__(self, pairs: list):
        super().__init__()
        self.pairs = pairs


def _unique_object(pairs: list) -> dict:
    """json's ``object_pairs_hook``: the object, unless it gives a key twice."""
    value = dict(pairs)
    if len(value) < len(pairs):
        raise _RepeatedKey(pairs)
    return value


class _Pairs(list):
    """An object's (key, value) pairs as the JSON text gives them, repeated keys too."""


def _first_repeat(value, path: tuple) -> tuple[tuple, str, int] | None:
    """The first object under ``value`` (parsed with :class:`_Pairs`) that gives a key twice: its path, the key and
    how many times it is given; the object's own keys before those of the values inside it."""
    if isinstance(value, _Pairs):
        keys = [key for key, _ in value]
        repeated = next((key for key in keys if keys.count(key) > 1), None)
        if repeated is not None:
            return path, repeated, keys.count(repeated)
        children = [(key, item) for key, item in value]
    elif isinstance(value, list):
        children = list(enumerate(value))
    else:
        return None
    for key, item in children:
        found = _first_repeat(item, (*path, key))
        if found is not None:
            return found
    return None


def first_repeated_key(raw: bytes | str) -> tuple[tuple, str, int] | None:
    """Where JSON text ``raw`` gives one object a key twice (e.g. two AV2 lane segments under one id): the path of
    that object (keys and list indices), the key and how many times it is given; None when no object does, or when
    ``raw`` is not JSON (its parser then says why). Every JSON parser the server uses keeps the last value of a
    repeated key, so the others would be dropped silently (a whole lane, or a whole ``lane_segments`` section).

    Examples
    --------
    >>> first_repeated_key(b'{"lane_segments": {"7": {"id": 7}, "7": {"id": 8}}}')
    (('lane_segments',), '7', 2)
    """
    try:
        json.loads(raw, object_pairs_hook=_unique_object)
        return None
    except _RepeatedKey as repeat:
        keys = [key for key, _ in repeat.pairs]
        key = next(key for key in keys if keys.count(key) > 1)
    except (ValueError, RecursionError):  # not JSON (a UnicodeDecodeError too), or nested too deep for json
        return None
    try:
        return _first_repeat(json.loads(raw, object_pairs_hook=_Pairs), ())
    except RecursionError:  # nested deeper than the walk can go: the key, not where it is (path None)
        return None, key, keys.count(key)


def repeated_key_error(raw: bytes | str, loc: tuple) -> RequestError | None:
    """:func:`first_repeated_key` of ``raw`` as a 422 located under ``loc`` (e.g. ``body.map.lane_segments.7``),
    naming the key; None when no key is repeated."""
    found = first_repeated_key(raw)
    if found is None:
        return None
    path, key, count = found
    once = "give each key once (a JSON parser keeps only the last, dropping the others)"
    if path is None:  # nested too deep to walk: the key, at the text as a whole
        return RequestError(loc, f"the key {key!r} is given {count} times in one object, nested too deep to "
                                 f"locate; {once}")
    return RequestError((*loc, *path, key), f"the key {key!r} is given {count} times in one object; {once}")


def _kept_keys(value) -> int:
    """The object keys a parse kept in ``value`` (a validated body: its models' given fields, and any JSON object in
    it), at most: a list is looked into where its first item is a model or an object (not a list of points: a count
    short of the kept keys only costs the second parse, which finds no repeated key)."""
    if isinstance(value, BaseModel):
        given = value.model_fields_set
        return len(given) + sum(_kept_keys(getattr(value, name)) for name in given)
    if isinstance(value, dict):
        return len(value) + sum(_kept_keys(item) for item in value.values())
    if isinstance(value, list) and value and isinstance(value[0], (BaseModel, dict)):
        return sum(_kept_keys(item) for item in value)
    return 0


def check_unique_keys(raw: bytes | str, parsed: BaseModel, loc: tuple = ("body",)) -> None:
    """A body whose JSON gives an object a key twice is a 422 naming the key and where (pydantic's parser kept the
    last value and dropped the others silently). Cheap where no key is repeated: the text's colons, then (where
    strings hold colons too) its keys (a scan for strings, well under a millisecond for a 0.6 MB request), are
    counted against the keys the parse kept; only a difference parses the text again to find the key.

    Raises
    ------
    RequestError
        If an object of ``raw`` gives a key more than once.
    """
    raw = raw.encode() if isinstance(raw, str) else raw
    kept = _kept_keys(parsed)
    # Every key is followed by a colon, so the text's colons bound its keys from above: when they are no more than
    # the kept keys (a body of numbers and plain ids: the usual request), no key can repeat, and the scan for
    # strings (half of this check's time) is not needed.
    if raw.count(b":") <= kept or _JSON_STRING.findall(raw).count(b":") <= kept:
        return
    error = repeated_key_error(raw, loc)
    if error is not None:
        raise error


def resolve_horizon(limits, body) -> None:
    """Set ``body.horizon_s`` (a request's or a frame's) to the model's horizon where the client gave none: the
    default is the served model's, never a constant (a default of 6 s refused every such request to a 3 s model)."""
    if body.horizon_s is None:
        body.horizon_s = limits.horizon_s


def check_forecast_options(limits, horizon_s: float, num_worlds: int, loc_prefix: tuple) -> None:
    """The options a model can serve (``limits``: anything with ``horizon_s`` and ``num_targets``, e.g. the runtime)."""
    if not 0.1 - 1e-9 <= horizon_s <= limits.horizon_s + 1e-9 or abs(horizon_s * 10 - round(horizon_s * 10)) > 1e-6:
        raise RequestError(
            (*loc_prefix, "horizon_s"), f"must be a multiple of 0.1 s in [0.1, {limits.horizon_s:g}] (the model's horizon)"
        )
    if not 1 <= num_worlds <= limits.num_targets:
        raise RequestError((*loc_prefix, "num_worlds"), f"is {num_worlds}; it must be 1 to {limits.num_targets} (the "
                                                        "worlds the served model dreams: its num_targets)")


def check_ego_plan(limits, ego_plan, loc: tuple) -> None:
    if ego_plan is not None and len(ego_plan) > limits.horizon_steps:
        raise RequestError(loc, f"at most {limits.horizon_steps} points (the model's horizon at 10 Hz)")


def check_scene_options(limits: RequestLimits, body, num_agents: int, num_lines: int) -> None:
    """A forecast request or a session's frame against the server's limits and the model's options."""
    if num_agents > limits.max_agents:
        raise RequestError(("body", "agents"), f"{num_agents} agents; at most {limits.max_agents} are served")
    if num_lines > limits.max_polylines:
        raise RequestError(("body", "lanes"), f"{num_lines} lanes and crosswalks; at most {limits.max_polylines}")
    resolve_horizon(limits, body)
    check_forecast_options(limits, body.horizon_s, body.num_worlds, ("body",))
    check_ego_plan(limits, body.ego_plan, ("body", "ego_plan"))


def featurize_forecast(raw: bytes, received: float, limits: RequestLimits) -> Featurized | Refused:
    """A ``POST /v1/forecast`` body to its scene; never raises for bad input. ``received``: ``time.monotonic()``
    once the request's body was in, from which it waits; a request already past its queue timeout is refused
    before any work is spent on it."""
    started = time.monotonic()
    if (started - received) * 1e3 > limits.queue_timeout_ms:
        return Refused("late", waited_s=started - received)
    t0 = time.perf_counter()
    try:
        body, histories = validate_forecast_json(without_bom(raw))
    except ValidationError as error:
        return Refused("invalid", errors=body_errors(error))
    try:
        check_unique_keys(without_bom(raw), body)
        check_scene_options(limits, body, len(body.agents), len(body.lanes) + len(body.crosswalks))
        scene = request_to_scene(body, limits.inputs, max_polylines=limits.max_polylines, histories=histories)
        plan = None if body.ego_plan is None else plan_to_scene(body.ego_plan, scene)
    except ValueError as error:  # a RequestError names its field; any other is not blamed on one
        located = as_request_error(error, "the request")
        return Refused("request", loc=located.loc, message=located.message)
    return Featurized(body.scenario_id, body.horizon_s, body.num_worlds, scene, plan, started,
                      time.perf_counter() - t0)


def _warm_process() -> int:
    """Imports a featurizing process needs (the AV2 map rule's too), before its first request."""
    import datamodules.av2_extractor  # noqa: F401

    return multiprocessing.current_process().pid


class FeaturizePool:
    """``processes`` spawned featurizing processes, or the ``fallback`` executor when ``processes`` is 0.

    The server's threads and onnxruntime sessions are never forked: processes are spawned. If a process dies (killed,
    out of memory), the pool is replaced, and the request that found it broken is featurized on ``fallback``: no
    admitted request is lost with it.
    """

    def __init__(self, processes: int, limits: RequestLimits, fallback: Executor):
        if processes < 0:
            raise ValueError("featurize_processes must be 0 or more")
        self.processes = processes
        self.limits = limits
        self._fallback = fallback
        self._pool = self._start() if processes else None

    def _start(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("spawn"))
        # Each process is started and warmed now, so the first requests do not pay for it (readiness waits).
        for future in [pool.submit(_warm_process) for _ in range(self.processes)]:
            future.result(timeout=300)
        return pool

    @property
    def pids(self) -> list[int]:
        return [] if self._pool is None else sorted(self._pool._processes)  # noqa: SLF001 (for RSS and tests)

    async def featurize(self, raw: bytes, received: float) -> Featurized | Refused:
        loop = asyncio.get_running_loop()
        pool = self._pool
        if pool is not None:
            try:
                return await loop.run_in_executor(pool, featurize_forecast, raw, received, self.limits)
            except BrokenProcessPool:
                if self._pool is pool:
                    log.error("a featurizing process died: starting a new one; meanwhile requests are featurized "
                              "in the server's process")
                    self._pool = None
                    pool.shutdown(wait=False, cancel_futures=True)
                    threading.Thread(target=self._restart, name="vrd-featurize-restart", daemon=True).start()
        # This request is not made to wait for the new process: it is featurized here, now.
        return await loop.run_in_executor(self._fallback, featurize_forecast, raw, received, self.limits)

    def _restart(self) -> None:
        try:
            self._pool = self._start()
        except Exception:  # noqa: BLE001  (the server goes on featurizing in its own process)
            log.exception("could not start a featurizing process; featurizing in the server's process")

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=False)
            self._pool = None
