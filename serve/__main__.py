"""``vrd serve`` / ``python -m serve``: run the forecast service with uvicorn."""

from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str] | None = None) -> None:
    from serve.app import ARTIFACTS_ENV, Settings, create_app
    from serve.runtime import ArtifactError

    defaults = Settings()
    parser = argparse.ArgumentParser(prog="vrd serve", description="serve `vrd export` artifacts over HTTP (onnxruntime, CPU)")
    parser.add_argument("--artifacts", default=os.environ.get(ARTIFACTS_ENV), help=f"export folder (default ${ARTIFACTS_ENV})")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: local only)")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    parser.add_argument("--max-agents", type=int, default=defaults.max_agents)
    parser.add_argument("--max-polylines", type=int, default=defaults.max_polylines)
    parser.add_argument("--max-body-bytes", type=int, default=defaults.max_body_bytes)
    parser.add_argument("--intra-op-threads", type=int, default=defaults.intra_op_threads,
                        help="onnxruntime threads per forecast (requests run concurrently in a thread pool)")
    parser.add_argument("--log-level", default="info")
    opts = parser.parse_args(argv)
    if not opts.artifacts:
        parser.error(f"--artifacts is required (or set {ARTIFACTS_ENV})")

    import uvicorn

    settings = Settings(
        max_agents=opts.max_agents,
        max_polylines=opts.max_polylines,
        max_body_bytes=opts.max_body_bytes,
        intra_op_threads=opts.intra_op_threads,
    )
    if opts.workers > 1:
        # Each worker builds its own app from the environment.
        os.environ[ARTIFACTS_ENV] = str(opts.artifacts)
        for name, value in vars(settings).items():
            os.environ[f"VRD_{name.upper()}"] = str(value)
        uvicorn.run("serve.app:create_app", factory=True, host=opts.host, port=opts.port, workers=opts.workers,
                    log_level=opts.log_level, access_log=False)
        return
    try:
        app = create_app(opts.artifacts, settings)
    except ArtifactError as error:
        print(f"vrd serve: cannot start: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    uvicorn.run(app, host=opts.host, port=opts.port, log_level=opts.log_level, access_log=False)


if __name__ == "__main__":
    main()
