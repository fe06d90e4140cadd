"""``piano-serve``: run the service with uvicorn (settings from ``PIANO_SERVE_*`` variables and ``.env``)."""

from __future__ import annotations

import argparse
import logging
import sys


def main(argv: list[str] | None = None) -> int:
    """Parse ``--host``/``--port`` (overriding the settings) and serve until interrupted."""
    import uvicorn

    from service.app import create_app
    from service.config import Settings

    parser = argparse.ArgumentParser(prog="piano-serve", description="PIANO hand bone inference service")
    parser.add_argument("--host", help="bind address (default: PIANO_SERVE_HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (default: PIANO_SERVE_PORT or 8000)")
    parser.add_argument("--log-level", help="debug, info, warning, error (default: PIANO_SERVE_LOG_LEVEL or info)")
    parser.add_argument(
        "--ray", action="store_true", help="run on Ray Serve (service.scale.ray_app; needs the scale extra)"
    )
    parser.add_argument("--ray-config", help="Serve config file for --ray (default: deploy/ray/serve_config.yaml)")
    parser.add_argument("--ray-address", help="for --ray: a running cluster (auto, HOST:PORT); default: start one")
    args = parser.parse_args(argv)
    if args.ray:
        try:
            from service.scale.ray_app import serve_main
        except ImportError as exc:
            parser.error(f"--ray needs the scale extra (pip install 'piano-serve[scale]'): {exc}")
        return serve_main(args.ray_config, host=args.host, port=args.port, address=args.ray_address)
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port), ("log_level", args.log_level)) if v}
    settings = Settings(**overrides)
    logging.basicConfig(
        level=settings.log_level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from service.log_privacy import keep_identifiers_out_of_logs

    keep_identifiers_out_of_logs(logging.getLogger().level)
    app = create_app(settings)
    try:
        from service.http_protocol import BoundedHttpToolsProtocol

        http: object = BoundedHttpToolsProtocol.with_limits(
            settings.max_request_head_bytes, settings.max_request_headers, settings.request_head_timeout_s
        )
    except ImportError:  # no httptools: h11, whose own limit is set below
        http = "h11"
    uvicorn.run(
        app,
        http=http,  # type: ignore[arg-type]
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        access_log=False,  # our access log names route templates only (no ids, file names or queries)
        timeout_keep_alive=5,
        h11_max_incomplete_event_size=settings.max_request_head_bytes,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
