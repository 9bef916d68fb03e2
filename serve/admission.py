"""Admission control's answer: a request the service will not take now gets a 503 with ``Retry-After`` and why."""

from __future__ import annotations

import enum
import math
import threading

from fastapi.responses import JSONResponse


class Reason(str, enum.Enum):
    """Why a request was not served (the ``reason`` of the 503 body and the label of the rejections metric)."""

    QUEUE_FULL = "queue_full"
    QUEUE_TIMEOUT = "queue_timeout"
    SHUTTING_DOWN = "shutting_down"
    NOT_READY = "not_ready"
    TOO_MANY_SESSIONS = "too_many_sessions"
    SESSION_MEMORY_FULL = "session_memory_full"
    TOO_MANY_UPLOADS = "too_many_uploads"
    UPLOAD_MEMORY_FULL = "upload_memory_full"


class Rejected(Exception):
    """The request was not admitted (or waited in the queue past its timeout before work began): a 503."""

    def __init__(self, reason: Reason, message: str, retry_after_s: float = 1.0, close: bool = False):
        super().__init__(message)
        self.reason = Reason(reason)
        self.message = message
        self.retry_after_s = retry_after_s
        self.close = close  # the rest of the body may still be on its way: the connection is closed

    def response(self) -> JSONResponse:
        return JSONResponse(
            status_code=503,
            content={"detail": self.message, "reason": self.reason.value},
            headers={"Retry-After": str(max(1, math.ceil(self.retry_after_s))),
                     **({"Connection": "close"} if self.close else {})},
        )


class Pass:
    """One holder's place in a bounded count (a :class:`Gate`'s, or the batcher's admitted requests), given back
    once however often :meth:`release` is called: ``give_back`` runs under ``lock``, the count's own lock."""

    def __init__(self, lock: threading.Lock, give_back):
        self._lock, self._give_back = lock, give_back
        self._held = True

    def release(self) -> None:
        with self._lock:
            if self._held:
                self._held = False
                self._give_back()


class Gate:
    """At most ``limit`` holders at once; one more is :class:`Rejected` with ``reason`` (a 503) at once, never made
    to wait.

    Parameters
    ----------
    limit : the most holders.
    reason, message : the rejection's reason and what it says.
    on_reject : called with ``reason`` on each rejection (the metrics).
    """

    def __init__(self, limit: int, reason: Reason, message: str, on_reject=None):
        if limit < 1:
            raise ValueError("a gate's limit must be at least 1")
        self.limit, self.reason, self.message = limit, Reason(reason), message
        self._on_reject = on_reject or (lambda reason: None)
        self._lock = threading.Lock()
        self._held = 0

    def __len__(self) -> int:
        return self._held

    def _give_back(self) -> None:
        self._held -= 1

    def enter(self) -> Pass:
        with self._lock:
            if self._held < self.limit:
                self._held += 1
                return Pass(self._lock, self._give_back)
        self._on_reject(self.reason)
        raise Rejected(self.reason, self.message)


class ByteBudget:
    """At most ``limit`` bytes held at once by all holders together (the bodies of the requests in flight): a charge
    that would pass it is :class:`Rejected` with ``reason`` (a 503) at once, never made to wait.

    Parameters
    ----------
    limit : the most bytes held.
    reason : the rejection's reason.
    on_reject : called with ``reason`` on each rejection (the metrics).
    """

    def __init__(self, limit: int, reason: Reason, on_reject=None):
        if limit < 1:
            raise ValueError("a byte budget's limit must be at least 1")
        self.limit, self.reason = limit, Reason(reason)
        self._on_reject = on_reject or (lambda reason: None)
        self._lock = threading.Lock()
        self.nbytes = 0

    def account(self) -> "Account":
        """A new holder's account, holding nothing yet."""
        return Account(self)

    def _charge(self, nbytes: int) -> None:
        with self._lock:
            if self.nbytes + nbytes <= self.limit:
                self.nbytes += nbytes
                return
            held = self.nbytes
        self._on_reject(self.reason)
        raise Rejected(self.reason, f"the request bodies in flight hold {held} bytes; this one's {nbytes} more would "
                                    f"pass the server's budget of {self.limit} bytes for them", close=True)

    def _give_back(self, nbytes: int) -> None:
        with self._lock:
            self.nbytes -= nbytes


class Account:
    """One holder's bytes in a :class:`ByteBudget`: grown as its body arrives, given back once by :meth:`release`."""

    def __init__(self, budget: ByteBudget):
        self._budget, self.held = budget, 0

    def grow_to(self, nbytes: int) -> None:
        """Hold at least ``nbytes`` in all (a request's declared or received body size so far).

        Raises
        ------
        Rejected
            If the budget cannot hold the growth (the connection is closed: the rest of the body may be on its way).
        """
        if nbytes > self.held:
            self._budget._charge(nbytes - self.held)
            self.held = nbytes

    def release(self) -> None:
        held, self.held = self.held, 0
        if held:
            self._budget._give_back(held)


class ArrivalAdmission:
    """Pure ASGI: a request to one of ``paths`` (POST) that arrives while the service would turn it away
    (``check``, e.g. :meth:`serve.batching.Batcher.check_admissible`, raises :class:`Rejected`) gets its 503 at
    once, before its body is read or any route runs; the server discards the body as it arrives, and the
    connection stays open. A client that sent ``Expect: 100-continue`` is told before it sends its body at all
    (uvicorn answers "100 Continue" only once the app reads the body), and that connection is closed.

    Under overload most requests are these: each one read its body (a forecast's is some 200 KB) and went through
    the routing only to be told the same, which took CPU from the requests being served. A request that passes is
    admitted, or not, once its body is here, as before: the queue's bound holds requests with their bodies, not
    slow uploads. ``paths`` are the routes that check nothing of a request before the queue but its headers (their
    401, 413 and 415 still come first) and record nothing when they refuse it.
    """

    def __init__(self, app, check, paths: frozenset[str]):
        self.app, self.check, self.paths = app, check, paths

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"] in self.paths:
            headers = dict(scope.get("headers") or [])
            try:
                # a compressed body's 415 comes first: no retry cures it
                if is_identity_coding(headers.get(b"content-encoding", b"").decode("latin-1")):
                    self.check()
            except Rejected as error:
                if headers.get(b"expect", b"").lower() == b"100-continue":
                    # The client waits for "100 Continue" before it sends its body, and never gets it: the
                    # connection is closed after the 503 (RFC 9110 10.1.1), or the body it may still send would be
                    # read as its next request.
                    error.close = True
                return await error.response()(scope, receive, send)
        return await self.app(scope, receive, send)


def is_identity_coding(content_encoding: str) -> bool:
    """Whether a ``Content-Encoding`` header's value sends the body as it is (none, or ``identity``): any other is
    refused with a 415 before the body is read, and before a full queue's 503, which a retry would not cure."""
    return content_encoding.strip().lower() in ("", "identity")
