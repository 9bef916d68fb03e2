"""Admission control's answer: a request the service will not take now gets a 503 with ``Retry-After`` and why."""

from __future__ import annotations

import enum
import math

from fastapi.responses import JSONResponse


class Reason(str, enum.Enum):
    """Why a request was not served (the ``reason`` of the 503 body and the label of the rejections metric)."""

    QUEUE_FULL = "queue_full"
    QUEUE_TIMEOUT = "queue_timeout"
    SHUTTING_DOWN = "shutting_down"
    NOT_READY = "not_ready"
    TOO_MANY_SESSIONS = "too_many_sessions"
    SESSION_MEMORY_FULL = "session_memory_full"


class Rejected(Exception):
    """The request was not admitted (or waited in the queue past its timeout before work began): a 503."""

    def __init__(self, reason: Reason, message: str, retry_after_s: float = 1.0):
        super().__init__(message)
        self.reason = Reason(reason)
        self.message = message
        self.retry_after_s = retry_after_s

    def response(self) -> JSONResponse:
        return JSONResponse(
            status_code=503,
            content={"detail": self.message, "reason": self.reason.value},
            headers={"Retry-After": str(max(1, math.ceil(self.retry_after_s)))},
        )
