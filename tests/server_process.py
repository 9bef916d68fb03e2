"""A real `python -m serve` (uvicorn) process on a free local port, for the tests that talk HTTP to it."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_server(artifacts: Path, log_path: Path, startup_s: float = 90.0, env: dict | None = None):
    """Serve ``artifacts`` until the block ends; yields the base URL. Output (the JSON log lines) goes to
    ``log_path``, complete once the block has ended (the process is terminated and waited for). ``env`` adds
    environment variables (an API key: the server is then up once it answers 401)."""
    import httpx

    port = free_port()
    with open(log_path, "w") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "serve", "--artifacts", str(artifacts), "--port", str(port)],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})}, stdout=log, stderr=subprocess.STDOUT,
        )
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + startup_s
            while True:
                assert process.poll() is None, Path(log_path).read_text()[-2000:]
                try:
                    if httpx.get(f"{url}/healthz", timeout=1).status_code in (200, 401):
                        break
                except httpx.TransportError:
                    pass
                assert time.monotonic() < deadline, f"the server did not come up within {startup_s:g} s"
                time.sleep(0.2)
            yield url
        finally:
            process.terminate()
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
