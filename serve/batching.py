"""Dynamic batching behind a bounded queue: one worker thread owns the onnxruntime sessions.

Requests that arrive together are padded into one encoder batch (:func:`datamodules.scene.pad_scenes`, whose masks
make the padding exact) and one dream batch, and split back per request. The worker is the only thread that runs
the graphs, so a small machine never runs many onnxruntime calls at once. A request is admitted once its body has
arrived (the server bounds the bodies on their way in apart, see ``serve.app.read_body``): at most ``max_queue``
admitted requests are in flight (featurizing, queued, or in the batch the worker runs) until each is answered, as Ray
Serve's ``max_ongoing_requests`` counts them, so every stage is bounded, not only the queue, and the requests in the
batch being run count against the bound too (they are part of the wait of the next one). One that cannot be
admitted, or that waited past its ``queue_timeout_ms`` before work began (counted from its body's arrival: waiting
for featurizing and then for the worker; the featurizing itself does not count), is rejected with
:class:`serve.admission.Rejected` (a 503). An admitted request is always finished: closing stops admission and lets
the worker drain the queue.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from datamodules.scene import SceneArrays, pad_scenes
from serve.admission import Pass, Reason, Rejected
from serve.runtime import _NUMPY_OPS, Runtime, encoder_inputs, world_probabilities
from vrd_lightning.model.dream_loop import pad_ego_plan


@dataclass
class BatchSettings:
    max_batch_size: int = 8
    max_batch_wait_ms: float = 2.0
    max_queue: int = 8
    queue_timeout_ms: float = 500.0


@dataclass
class ForecastJob:
    """One request's scene and options; ``ego_plan`` is (H, 2) in the scene frame."""

    scene: SceneArrays
    num_worlds: int
    horizon_steps: int
    ego_plan: np.ndarray | None = None
    arrived: float = field(default_factory=time.monotonic)  # the body's arrival (plus featurizing time): the queue timeout counts from here
    enqueued: float = 0.0  # from here (its body was read and featurized before it was queued)
    deadline: float = float("inf")
    future: Future = field(default_factory=Future)
    ticket: Pass | None = None  # its place among the max_queue in flight: released once it is answered or it ends


@dataclass
class JobResult:
    trajectories: np.ndarray  # (K, A, H, 2) scene frame
    probabilities: np.ndarray  # (K,)
    timing_ms: dict  # queue, encode, dream (of the batch this request was in), batch_size


class Batcher:
    """The worker thread, its queue, and the batching of :class:`ForecastJob` s.

    Parameters
    ----------
    runtime : the graphs; only the worker thread calls them once :meth:`start` ran.
    settings : batch size, batching window, queue bound and queue timeout.
    on_batch : called by the worker with (batch size, stage seconds) after each batch (the metrics).
    on_reject : called with the :class:`Reason` of every rejection.
    """

    def __init__(self, runtime: Runtime, settings: BatchSettings, on_batch=None, on_reject=None):
        if settings.max_batch_size < 1 or settings.max_queue < 1:
            raise ValueError("max_batch_size and max_queue must be at least 1")
        self.runtime = runtime
        self.settings = settings
        self._queue: queue.Queue[ForecastJob] = queue.Queue()  # bounded by admission
        self._lock = threading.Lock()
        self._admitted = 0
        self._running = 0  # of the admitted, those in the batch the worker runs now
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._on_batch = on_batch or (lambda size, stages: None)
        self._on_reject = on_reject or (lambda reason: None)
        self._batch_seconds = 0.05  # running mean of a batch's time, for Retry-After
        self._request_seconds = 0.0  # running mean of the worker's time per request, for the wait checked at admission

    # --- admission -------------------------------------------------------------------------------------------------
    @property
    def queue_depth(self) -> int:
        """Admitted requests the worker has not taken yet (featurizing or queued)."""
        return self._admitted - self._running

    @property
    def in_flight(self) -> int:
        """Admitted requests not answered yet: what ``max_queue`` bounds."""
        return self._admitted

    def _reject(self, reason: Reason, message: str) -> Rejected:
        self._on_reject(reason)
        waits = self.queue_depth / self.settings.max_batch_size + 1
        return Rejected(reason, message, retry_after_s=waits * self._batch_seconds)

    def _release_admitted(self) -> None:
        self._admitted -= 1

    def _refusal(self) -> tuple[Reason, str] | None:
        """Why a request would be turned away now (the caller holds ``_lock``), or None."""
        if self._closing.is_set():
            return Reason.SHUTTING_DOWN, "the server is shutting down"
        if self._admitted >= self.settings.max_queue:
            return Reason.QUEUE_FULL, (f"the queue is full ({self.settings.max_queue} requests in flight: featurizing, "
                                       "queued or being run)")
        if self._admitted * self._request_seconds * 1e3 > self.settings.queue_timeout_ms:
            # It would time out in the queue: say so now, before it is featurized, rather than after.
            return Reason.QUEUE_TIMEOUT, (f"{self._admitted} requests wait, about "
                                          f"{self._admitted * self._request_seconds * 1e3:.0f} ms of work, more than "
                                          f"the queue timeout of {self.settings.queue_timeout_ms:g} ms")
        return None

    def admit(self) -> Pass:
        """A place for one request, or :class:`Rejected` now (before it is parsed and featurized)."""
        with self._lock:
            refusal = self._refusal()
            if refusal is None:
                self._admitted += 1
                return Pass(self._lock, self._release_admitted)
        raise self._reject(*refusal)

    def check_admissible(self) -> None:
        """Raise the :class:`Rejected` that :meth:`admit` would raise now, without taking a place: a request that
        arrives while the queue is full is turned away before its body is read (:class:`serve.admission.
        ArrivalAdmission`); one that passes is admitted, or not, once its body is here."""
        with self._lock:
            refusal = self._refusal()
        if refusal is not None:
            raise self._reject(*refusal)

    def check_deadline(self, since: float) -> None:
        """Raise :class:`Rejected` if a request waiting since ``since`` (monotonic: its body's arrival) is already
        past its queue timeout: checked before it is featurized, so no CPU goes to a request that would be turned
        away anyway."""
        waited_s = time.monotonic() - since
        if waited_s * 1e3 > self.settings.queue_timeout_ms:
            raise self.late(waited_s)

    def late(self, waited_s: float) -> Rejected:
        """The rejection of a request that waited ``waited_s`` before work began, past its queue timeout."""
        return self._reject(Reason.QUEUE_TIMEOUT, self._timeout_message(waited_s))

    def _timeout_message(self, waited_s: float) -> str:
        return (f"waited {waited_s * 1e3:.0f} ms, past the queue timeout of {self.settings.queue_timeout_ms:g} ms, "
                "before work began")

    def submit(self, job: ForecastJob) -> Future:
        """Queue ``job`` (admitting it first if it holds no ticket); its future gets a :class:`JobResult`, or
        :class:`Rejected` if it waits past its deadline."""
        if job.ticket is None:
            job.ticket = self.admit()
        elif self._closing.is_set():
            job.ticket.release()
            raise self._reject(Reason.SHUTTING_DOWN, "the server is shutting down")
        job.enqueued = time.monotonic()
        job.deadline = job.arrived + self.settings.queue_timeout_ms / 1e3
        self._queue.put_nowait(job)
        return job.future

    async def run(self, job: ForecastJob) -> JobResult:
        """:meth:`submit` and await the answer without holding a thread."""
        return await asyncio.wrap_future(self.submit(job))

    # --- the worker ------------------------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="vrd-batcher", daemon=True)
            self._thread.start()

    def close(self, timeout_s: float = 30.0) -> bool:
        """Stop admitting; wait up to ``timeout_s`` for the queued requests to finish. True if all finished."""
        self._closing.set()
        if self._thread is None:
            return self._queue.empty()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _work(self) -> None:
        while True:
            try:
                first = self._queue.get(timeout=0.05)
            except queue.Empty:
                if self._closing.is_set():
                    return
                continue
            jobs = self._gather(first)
            if jobs:
                self._serve(jobs)

    def _gather(self, first: ForecastJob) -> list[ForecastJob]:
        """The first job and what arrives within ``max_batch_wait_ms`` (up to ``max_batch_size``), expired dropped."""
        jobs = [first]
        window_ends = time.monotonic() + self.settings.max_batch_wait_ms / 1e3
        while len(jobs) < self.settings.max_batch_size:
            if self._admitted <= len(jobs):
                # No other request is admitted (queued, or still being featurized): none can join this
                # batch, so waiting out the window would only delay this one (a lone caller pays no window).
                break
            remaining = window_ends - time.monotonic()
            try:
                jobs.append(self._queue.get_nowait() if remaining <= 0 else self._queue.get(timeout=remaining))
            except queue.Empty:
                break
        now = time.monotonic()
        live = []
        for job in jobs:
            if now > job.deadline:
                job.ticket.release()
                job.future.set_exception(self._reject(Reason.QUEUE_TIMEOUT, self._timeout_message(now - job.arrived)))
            elif job.future.set_running_or_notify_cancel():
                live.append(job)
            else:  # cancelled while it waited
                job.ticket.release()
        return live

    def _serve(self, jobs: list[ForecastJob]) -> None:
        started = time.monotonic()
        with self._lock:
            self._running = len(jobs)
        try:
            results, stages = forecast_batch(self.runtime, jobs)
        except Exception as error:  # onnxruntime's own errors: every waiting request gets the error, none hangs
            self._answered(jobs)
            for job in jobs:
                job.future.set_exception(error)
            return
        elapsed = time.monotonic() - started
        self._batch_seconds = 0.8 * self._batch_seconds + 0.2 * elapsed
        per_request = elapsed / len(jobs)
        self._request_seconds = per_request if not self._request_seconds else 0.8 * self._request_seconds + 0.2 * per_request
        self._answered(jobs)
        for job, result in zip(jobs, results):
            result.timing_ms["queue"] = round((started - job.enqueued) * 1e3, 3)
            job.future.set_result(result)
        self._on_batch(len(jobs), {**stages, "queue": [started - job.enqueued for job in jobs]})

    def _answered(self, jobs: list[ForecastJob]) -> None:
        """``jobs``' places given back, before their answers are set: a caller answered may send its next request
        at once, and finds its place free."""
        with self._lock:
            self._running = 0
        for job in jobs:
            job.ticket.release()


def forecast_batch(runtime: Runtime, jobs: list[ForecastJob]) -> tuple[list[JobResult], dict]:
    """Forecast several requests with one encoder call and one dream call per kind (planner's plan, given plan).

    Row ``r`` of the dream batch dreams world ``worlds[r]`` of scene ``scene_of[r]``. Dreaming longer than a request
    asked for is exact: the dream's first steps do not depend on how many follow (see :meth:`Runtime.dream`).
    """
    t0 = time.perf_counter()
    feeds = encoder_inputs(pad_scenes([job.scene for job in jobs]))
    encoded = runtime.encode(feeds)
    t1 = time.perf_counter()
    positions: list[np.ndarray | None] = [None] * len(jobs)
    for with_plan in (False, True):
        members = [i for i, job in enumerate(jobs) if (job.ego_plan is not None) == with_plan]
        if not members:
            continue
        scene_of = np.concatenate([np.full(jobs[i].num_worlds, i) for i in members])
        worlds = np.concatenate([np.arange(jobs[i].num_worlds) for i in members])
        plans = None
        if with_plan:
            # Each plan padded as the dream pads it, so that plans of different lengths stack.
            plans = np.stack([pad_ego_plan(np.asarray(jobs[i].ego_plan, np.float32)[None], runtime.schedule, _NUMPY_OPS)[0]
                              for i in scene_of])
        steps = max(runtime.num_steps_for(jobs[i].horizon_steps) for i in members)
        rows = {name: value[scene_of] for name, value in encoded.items()}
        dreamed = runtime.dream(rows, feeds["ego_mask"][scene_of], worlds, plans, steps)
        start = 0
        for i in members:
            job = jobs[i]
            block = dreamed[start : start + job.num_worlds, : job.scene.num_agents, : job.horizon_steps]
            positions[i] = block
            start += job.num_worlds
    t2 = time.perf_counter()
    stage_ms = {"encode": round((t1 - t0) * 1e3, 3), "dream": round((t2 - t1) * 1e3, 3), "batch_size": len(jobs)}
    results = [
        JobResult(positions[i], world_probabilities(encoded["world_log_prob"][i : i + 1], job.num_worlds)[0], dict(stage_ms))
        for i, job in enumerate(jobs)
    ]
    return results, {"encode": t1 - t0, "dream": t2 - t1}
