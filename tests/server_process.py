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


def start_server(artifacts: Path, *flags: str, probe: str = "/healthz", startup_s: float = 90.0):
    """``python -m serve`` with extra ``flags`` once ``probe`` answers 200: (process, base URL), for tests that
    signal the process themselves; stderr is piped (the JSON log lines)."""
    import httpx

    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "serve", "--artifacts", str(artifacts), "--port", str(port), *flags],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + startup_s
    while True:
        if process.poll() is not None:
            raise AssertionError(process.stderr.read()[-2000:])
        try:
            if httpx.get(f"{url}{probe}", timeout=1).status_code == 200:
                return process, url
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"the server did not come up within {startup_s:g} s")
        time.sleep(0.2)
