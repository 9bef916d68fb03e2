"""Readiness and graceful shutdown: ``/readyz`` fails at once on SIGTERM, admitted requests finish, exit 0."""

from __future__ import annotations

import json
import logging
import signal
import threading
from dataclasses import dataclass, field

import uvicorn

log = logging.getLogger("serve")


@dataclass
class Lifecycle:
    """``ready``: the graphs are loaded and warmed and the worker runs; ``draining``: shutting down."""

    ready: bool = False
    draining: bool = False
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def serving(self) -> bool:
        return self.ready and not self.draining

    def begin_shutdown(self) -> None:
        with self._lock:
            if not self.draining:
                self.draining = True
                log.info(json.dumps({"event": "shutdown", "ready": False}))


class DrainingServer(uvicorn.Server):
    """uvicorn, but SIGTERM first fails readiness, keeps serving for ``shutdown_delay_s`` (so a load balancer stops
    sending), then shuts down gracefully (in-flight requests finish, up to uvicorn's ``timeout_graceful_shutdown``)
    and the process exits 0 rather than re-raising the signal."""

    def __init__(self, config: uvicorn.Config, lifecycle: Lifecycle, shutdown_delay_s: float = 0.0):
        super().__init__(config)
        self.lifecycle = lifecycle
        self.shutdown_delay_s = shutdown_delay_s

    def handle_exit(self, sig, frame) -> None:
        if sig != signal.SIGTERM:
            return super().handle_exit(sig, frame)
        self.lifecycle.begin_shutdown()

        def stop():
            self.should_exit = True

        if self.shutdown_delay_s > 0:
            threading.Timer(self.shutdown_delay_s, stop).start()
        else:
            stop()
