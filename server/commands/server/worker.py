"""`slopewatch server worker`: a Celery worker (executor = "celery") on any host that sees the database and data."""

from __future__ import annotations

import argparse
import os

from server.commands.server._common import add_config, open_ctx
from shared.errors import SlopewatchError

NAME = "worker"
HELP = "run a Celery worker for executor = 'celery' (one job at a time; needs the database and the data folder)"
DESCRIPTION = """\
Run a Celery worker taking epochs from the RabbitMQ broker at processing.broker_url, on any host that
reaches the database and sees the server's data folder (shared storage, same path). One process, one job at
a time, prefetch 1, late acknowledgement: a killed worker's job is redelivered and retaken; the database's
lease fence keeps exactly one result per epoch. Stop it with SIGTERM (it finishes its job first).

  slopewatch server worker --config /etc/slopewatch/server.toml
  slopewatch server worker --config server.toml --hostname node-b
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of worker."""
    add_config(parser)
    parser.add_argument("--hostname", help="this worker's host name in the workers table and Celery "
                                           "(default: the machine's)")


def run(args: argparse.Namespace) -> int:
    """Start the Celery worker in this process (returns when it stops)."""
    try:
        from server.processing.celery_app import CONFIG_ENV, make_app, worker_argv
    except ModuleNotFoundError as exc:
        raise SlopewatchError(f"the Python module {exc.name!r} is not installed; `server worker` needs Celery: "
                              "pip install 'slopewatch[server]'") from None
    from server.processing.heartbeats import HOST_ENV, worker_host
    ctx = open_ctx(args)
    try:
        config = ctx.config
        if config.processing.executor != "celery":
            raise SlopewatchError(f"{args.config}: processing.executor is {config.processing.executor!r}; "
                                  "`server worker` is for executor = 'celery' (set it and broker_url), the local "
                                  "executor's workers are started by `server serve`")
        from server.processing.stages import check_stages
        check_stages(config, str(args.config))
    finally:
        ctx.close()
    os.environ[CONFIG_ENV] = os.path.abspath(args.config)  # the pool processes open their own context
    if args.hostname:
        os.environ[HOST_ENV] = args.hostname
    app = make_app(config)
    app.worker_main(worker_argv(config, worker_host()))
    return 0
