"""``vrd serve`` / ``python -m serve``: run the forecast service with uvicorn."""

from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import logging
import math
import os
import sys

LOCAL_HOSTS = ("localhost",)


def is_loopback(host: str) -> bool:
    if host in LOCAL_HOSTS:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def cannot_start(error: Exception) -> None:
    """Stop ``vrd serve`` with one line saying why (exit status 2), not a traceback."""
    print(f"vrd serve: cannot start: {error}", file=sys.stderr)
    raise SystemExit(2) from None


def main(argv: list[str] | None = None) -> None:
    from uvicorn.config import LOG_LEVELS  # --log-level's words, as uvicorn takes them (trace: its level 5)

    from serve.app import ARTIFACTS_ENV, Settings, SettingError, configure_logging, create_app
    from serve.auth import API_KEY_ENV, load_api_key
    from serve.runtime import ArtifactError

    try:
        defaults = Settings.from_env()
    except ValueError as error:  # a VRD_<NAME> of the wrong kind: one line, not a traceback
        print(f"vrd serve: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    parser = argparse.ArgumentParser(prog="vrd serve", description="serve `vrd export` artifacts over HTTP (onnxruntime, CPU)")
    parser.add_argument("--artifacts", default=os.environ.get(ARTIFACTS_ENV), help=f"export folder (default ${ARTIFACTS_ENV})")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: local only)")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--workers", type=int, default=1,
                        help="processes that serve (1 only: run one vrd serve per port behind the load balancer)")
    parser.add_argument("--max-agents", type=int, default=defaults.max_agents)
    parser.add_argument("--max-polylines", type=int, default=defaults.max_polylines)
    parser.add_argument("--max-body-bytes", type=int, default=defaults.max_body_bytes)
    parser.add_argument("--intra-op-threads", type=int, default=defaults.intra_op_threads,
                        help="onnxruntime threads of the batch worker")
    parser.add_argument("--allow-spinning", action="store_true", default=defaults.allow_spinning,
                        help="let idle intra-op threads spin (with --intra-op-threads above 1)")
    parser.add_argument("--max-batch-size", type=int, default=defaults.max_batch_size,
                        help="requests per encoder/dream batch (1 turns batching off)")
    parser.add_argument("--max-batch-wait-ms", type=float, default=defaults.max_batch_wait_ms,
                        help="how long the worker waits for more requests to join a batch")
    parser.add_argument("--max-queue", type=int, default=defaults.max_queue, help="requests in flight (featurizing, queued or being run); more get 503")
    parser.add_argument("--queue-timeout-ms", type=float, default=defaults.queue_timeout_ms,
                        help="a request still waiting after this gets 503")
    parser.add_argument("--max-uploads", type=int, default=defaults.max_uploads,
                        help="requests that may be sending their bodies at once (held until queued); more get 503")
    parser.add_argument("--max-body-bytes-in-flight", type=int, default=defaults.max_body_bytes_in_flight,
                        help="bytes the bodies of all requests in flight may hold together (0: 64 MiB, or "
                             "--max-body-bytes if larger; else at least --max-body-bytes); past it, 503")
    parser.add_argument("--body-timeout-s", type=float, default=defaults.body_timeout_s,
                        help="a request whose whole body has not arrived after this gets 408")
    parser.add_argument("--featurize-threads", type=int, default=defaults.featurize_threads,
                        help="threads that featurize AV2 uploads and session frames (Python, under the GIL)")
    parser.add_argument("--featurize-processes", type=int, default=defaults.featurize_processes,
                        help="processes that parse and featurize POST /v1/forecast bodies off the server's GIL "
                             "(0: on the featurize thread)")
    parser.add_argument("--max-sessions", type=int, default=defaults.max_sessions)
    parser.add_argument("--max-session-bytes", type=int, default=defaults.max_session_bytes,
                        help="bytes the open sessions' maps, and their windows at their most, may hold together "
                             "(as arrays); past it, 503")
    parser.add_argument("--session-ttl-s", type=float, default=defaults.session_ttl_s)
    parser.add_argument("--drain-timeout-s", type=float, default=defaults.drain_timeout_s,
                        help="on SIGTERM, how long admitted requests may take to finish")
    parser.add_argument("--shutdown-delay-s", type=float, default=0.0,
                        help="on SIGTERM, keep serving this long with /readyz failing, before draining")
    parser.add_argument("--keep-alive-s", type=float, default=5.0,
                        help="how long an idle keep-alive connection is kept open (uvicorn's 5 s by default); "
                             "behind a load balancer, set it above the balancer's idle timeout")
    parser.add_argument("--docs", action="store_true", default=defaults.docs,
                        help="serve the interactive API docs at /docs and /redoc (their pages load scripts from a CDN)")
    parser.add_argument("--api-key-file", default=None, help=f"require this key as a Bearer token (or set ${API_KEY_ENV})")
    parser.add_argument("--log-level", default="info", choices=sorted(LOG_LEVELS, key=LOG_LEVELS.get),
                        help="of uvicorn's log and the service's JSON lines (one a request at info)")
    opts = parser.parse_args(argv)
    if not opts.artifacts:
        parser.error(f"--artifacts is required (or set {ARTIFACTS_ENV})")
    if not 0 <= opts.port <= 65535:
        parser.error(f"--port is {opts.port}; it must be 0 to 65535")
    if opts.workers != 1:
        # uvicorn's workers share one port, and the kernel hands each connection to any of them, while each holds
        # its own sessions, metrics and admission bounds: a session's frames got 404 from the other worker, a scrape
        # of /metrics one worker's counts, and uvicorn's supervisor neither delayed nor cut short a stalled upload at
        # SIGTERM (DrainingServer's shutdown). One process per port, as many as the machine holds, has none of that.
        parser.error(f"--workers is {opts.workers}; it must be 1: a worker's sessions, metrics and limits are its own "
                     "and uvicorn's workers share one port, so run one vrd serve per port behind the load balancer")
    if not 0 <= opts.shutdown_delay_s < float("inf"):
        parser.error(f"--shutdown-delay-s is {opts.shutdown_delay_s}; it must be a finite number at least 0")
    if not 0 < opts.keep_alive_s < float("inf"):
        parser.error(f"--keep-alive-s is {opts.keep_alive_s}; it must be a finite number above 0")
    try:
        api_key = load_api_key(opts.api_key_file)
    except ValueError as error:
        parser.error(str(error))

    import uvicorn

    from serve.lifecycle import DrainingServer

    def bad_flag(error: SettingError) -> None:
        parser.error(f"--{error.name.replace('_', '-')} is {error.value!r}; it must be {error.constraint}")

    try:  # the flags over the environment's settings: those without a flag (VRD_INTER_OP_THREADS, VRD_WARMUP) too
        settings = dataclasses.replace(
            defaults,
            max_agents=opts.max_agents,
            max_polylines=opts.max_polylines,
            max_body_bytes=opts.max_body_bytes,
            intra_op_threads=opts.intra_op_threads,
            allow_spinning=opts.allow_spinning,
            max_batch_size=opts.max_batch_size,
            max_batch_wait_ms=opts.max_batch_wait_ms,
            max_queue=opts.max_queue,
            queue_timeout_ms=opts.queue_timeout_ms,
            max_uploads=opts.max_uploads,
            body_timeout_s=opts.body_timeout_s,
            max_body_bytes_in_flight=opts.max_body_bytes_in_flight,
            featurize_threads=opts.featurize_threads,
            featurize_processes=opts.featurize_processes,
            max_sessions=opts.max_sessions,
            max_session_bytes=opts.max_session_bytes,
            session_ttl_s=opts.session_ttl_s,
            drain_timeout_s=opts.drain_timeout_s,
            docs=opts.docs,
        )
    except SettingError as error:
        bad_flag(error)
    # uvicorn's wait for in-flight requests at shutdown, whole seconds: 0 would cancel them at once.
    graceful_s = max(1, math.ceil(settings.drain_timeout_s))
    configure_logging(LOG_LEVELS[opts.log_level])
    if not is_loopback(opts.host):
        logging.getLogger("serve").warning(
            f"binding to {opts.host}: the service is reachable from other machines"
            + ("" if api_key else f" and asks for no API key (set ${API_KEY_ENV} or --api-key-file)")
        )
    try:
        app = create_app(opts.artifacts, settings, api_key=api_key or "")
    except ArtifactError as error:
        cannot_start(error)
    except SettingError as error:
        bad_flag(error)
    # A balancer that keeps an idle connection longer than the server sends its next request on a connection the
    # server is closing, and answers that request 502: uvicorn's 5 s is under every common balancer's idle timeout.
    config = uvicorn.Config(app, host=opts.host, port=opts.port, log_level=opts.log_level, access_log=False,
                            timeout_graceful_shutdown=graceful_s, timeout_keep_alive=opts.keep_alive_s)
    DrainingServer(config, app.state.lifecycle, opts.shutdown_delay_s).run()


if __name__ == "__main__":
    main()
