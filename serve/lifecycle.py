"""Readiness and graceful shutdown: ``/readyz`` fails at once on SIGTERM, admitted requests finish, exit 0."""

from __future__ import annotations

import asyncio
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
    #: Resolved once the server stops (see :meth:`stop_receiving`); made on the serving loop by :meth:`bind`.
    _stopped: asyncio.Future | None = field(default=None, repr=False)

    @property
    def serving(self) -> bool:
        return self.ready and not self.draining

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Make :attr:`receiving_stopped` on ``loop``, the one that serves (the app's lifespan calls this)."""
        self._stopped = loop.create_future()

    @property
    def receiving_stopped(self) -> asyncio.Future | None:
        """Done once the server stops: a body still on its way is not waited for. None before :meth:`bind`."""
        return self._stopped

    def stop_receiving(self) -> None:
        """The server stops: bodies that have not arrived are cut short (a 503 at once) rather than waited for up to
        the body timeout, which held the shutdown that long for a stalled upload. Safe from any thread."""
        stopped = self._stopped
        if stopped is not None and not stopped.get_loop().is_closed():
            stopped.get_loop().call_soon_threadsafe(lambda: stopped.done() or stopped.set_result(None))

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

    async def shutdown(self, sockets=None) -> None:
        self.lifecycle.stop_receiving()  # before uvicorn waits for the requests in flight
        await super().shutdown(sockets)

    def handle_exit(self, sig, frame) -> None:
        if sig != signal.SIGTERM:
            return super().handle_exit(sig, frame)
        self.lifecycle.begin_shutdown()

        def stop():
            self.should_exit = True

        if self.shutdown_delay_s > 0:
            # A daemon: a server that stops otherwise within the delay (a SIGINT) exits then, rather than its process
            # waiting out the rest of the delay for the timer.
            timer = threading.Timer(self.shutdown_delay_s, stop)
            timer.daemon = True
            timer.start()
        else:
            stop()
