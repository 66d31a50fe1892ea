"""``ccert serve``: the coordinator — HTTP API, Zenoh router + job dispatcher, local workers.

    ccert serve                     # everything on this machine, nothing to set up
    ccert serve --site DIR --database-url URL [--upgrade] [--workers N] ...
    ccert serve [--config FILE] [--data-dir DIR] [--database-url URL [--upgrade]]
                [--host H] [--http-port N] [--zenoh-port N | --zenoh-listen EP ...]
                [--zenoh-connect EP ...] [--zenoh-config FILE] [--workers N]
                [--deployment NAME] [--no-zenoh]

With no arguments: SQLite under ./ccert-data (migrated automatically: it is our own file),
an in-process Zenoh router on tcp/127.0.0.1:7447, HTTP on 127.0.0.1:8000 and 2 local worker
processes.  The router requires the deployment's own credentials (``<data-dir>/zenoh/``:
``zenoh-users.txt``, ``router.json5`` and the workers' ``worker.json5``, all mode 0600) and
applies the site's access-control list; each local worker gets a fresh worker token.  A
router listening beyond loopback without authentication and TLS (``--zenoh-listen
tcp/0.0.0.0:7447``) is refused unless ``--insecure`` is given, which prints a warning at every
start.  It prints the URL and a new team token, and writes the client config
``<data-dir>/client.json`` (``{"url", "token"}``, mode 0600; ``export CCERT_CONFIG=…`` for
``ccert campaign …``).

A real site: ``ccert serve --site DIR --database-url URL`` with a directory made by ``ccert
site init DIR --deployment NAME`` (cli/cmd_site.py): the site's router with user/password
authentication, access control and TLS (refused with one line if any piece is missing), no
multicast scouting, no local workers by default, and an explicit database.  By hand:
``--database-url postgresql+psycopg://…`` (an explicit database must be at the
schema head: ``ccert db upgrade`` or ``--upgrade``), ``--zenoh-listen tcp/0.0.0.0:7447`` (or
``--zenoh-connect`` to an external router, the coordinator then being a Zenoh client) with
``--zenoh-config`` for auth / TLS / access control, and ``--workers 0`` with ``ccert worker``
on the lab machines (deploy/README.md).  ``--no-zenoh`` runs every job in-process instead.
Settings also come from ``--config FILE`` (JSON or TOML) and ``CCERT_*`` variables
(service/settings.py); flags win over both.

The precomputation is left to the Zenoh workers; the exact gaps / κ bands a request needs are
computed in the request unless a worker claims them first.  SIGTERM / SIGINT: the workers
finish or release their jobs, the dispatcher stops, the Zenoh session closes, exit 0.

The old flags stay as aliases: ``--db`` (``--database-url``), ``--port`` (``--http-port``).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from pathlib import Path
from typing import Any

from ccert.schemas.documents import SchemaError

DEFAULT_ZENOH_PORT = 7447
DEFAULT_LOCAL_WORKERS = 2


def register(sub: Any) -> None:
    s = sub.add_parser(
        "serve", help="run the coordinator: HTTP API, Zenoh router and local workers"
    )
    s.add_argument(
        "--config",
        metavar="FILE",
        help="settings file, JSON or TOML (keys as in service/settings.py)",
    )
    s.add_argument(
        "--site",
        metavar="DIR",
        help="a real site (a directory made by `ccert site init`): its router "
        "with user/password authentication, access control and TLS, no local "
        "workers; needs an explicit --database-url",
    )
    s.add_argument(
        "--data-dir",
        default=None,
        help="data directory: the embedded SQLite database, client.json, worker "
        "logs (default: $CCERT_DATA_DIR or ccert-data)",
    )
    s.add_argument(
        "--database-url",
        "--db",
        dest="db",
        metavar="URL",
        help="database URL, e.g. postgresql+psycopg://user@host/db (default: "
        "$CCERT_DATABASE_URL or SQLite under --data-dir)",
    )
    s.add_argument(
        "--upgrade",
        action="store_true",
        help="apply the database migrations before starting (automatic for the "
        "embedded SQLite default)",
    )
    s.add_argument("--host", default=None, help="HTTP address (default 127.0.0.1)")
    s.add_argument(
        "--http-port",
        "--port",
        dest="port",
        type=int,
        default=None,
        metavar="N",
        help="HTTP port (default 8000; 0: any free port)",
    )
    s.add_argument(
        "--zenoh-port",
        type=int,
        default=None,
        metavar="N",
        help=f"in-process Zenoh router on tcp/127.0.0.1:N (default {DEFAULT_ZENOH_PORT})",
    )
    s.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="in-process router endpoint instead, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    s.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="use the external router at ENDPOINT instead of an in-process one (repeatable)",
    )
    s.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh JSON5 config of the coordinator's session (auth, TLS, access "
        "control; e.g. deploy/zenoh/router-site.json5)",
    )
    s.add_argument(
        "--no-zenoh",
        action="store_true",
        help="no Zenoh and no workers: every job runs in this process",
    )
    s.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help=f"local worker processes (default {DEFAULT_LOCAL_WORKERS}; 0: none, "
        "the workers connect from elsewhere)",
    )
    s.add_argument(
        "--worker-config",
        metavar="FILE",
        help="Zenoh client config of the local workers (credentials)",
    )
    s.add_argument(
        "--worker-lease",
        type=float,
        default=None,
        metavar="S",
        help="job lease of the Zenoh workers in seconds (default 30)",
    )
    s.add_argument(
        "--deployment", default=None, help="Zenoh key prefix ccert/<deployment>/ (default: default)"
    )
    s.add_argument(
        "--insecure",
        action="store_true",
        help="allow a Zenoh router listening beyond loopback without authentication and "
        "TLS (a warning is printed at every start)",
    )
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_serve, human=_print_stopped)


def _print_stopped(_out: dict[str, Any]) -> None:
    print("service stopped", file=sys.stderr)


def resolve_settings(args: argparse.Namespace) -> Any:
    """The settings of ``args``: defaults < --config file < environment < flags, with the
    embedded defaults of ``serve`` (router on 7447, 2 workers) where nothing chose."""
    from ccert.service.settings import Settings

    for name, port in (("--http-port", args.port), ("--zenoh-port", args.zenoh_port)):
        if port is not None and not 0 <= port <= 65535:
            raise SchemaError(f"{name}: {port} is not a TCP port")
    if args.zenoh_port == 0:
        raise SchemaError("--zenoh-port: give a fixed port (the workers must know it)")
    if args.workers is not None and args.workers < 0:
        raise SchemaError(f"--workers: {args.workers} must be ≥ 0")
    if args.zenoh_port is not None and args.zenoh_listen:
        raise SchemaError("give --zenoh-port or --zenoh-listen, not both")
    if args.no_zenoh and (
        args.zenoh_port is not None or args.zenoh_listen or args.zenoh_connect or args.workers
    ):
        raise SchemaError("--no-zenoh excludes the Zenoh options and --workers N")
    if args.deployment is not None:
        from ccert.schemas.messages import check_key_chunk

        try:
            check_key_chunk(args.deployment, "--deployment")
        except ValueError as exc:
            raise SchemaError(str(exc)) from None
    site = None if getattr(args, "site", None) is None else Path(args.site).absolute()
    config = args.config
    if site is not None:
        for given, flag in (
            (args.config, "--config"),
            (args.zenoh_connect, "--zenoh-connect"),
            (args.no_zenoh, "--no-zenoh"),
            (args.zenoh_port, "--zenoh-port"),
        ):
            if given:
                raise SchemaError(
                    f"--site excludes {flag} (the site's router runs in this "
                    "process; its settings are DIR/ccert.json)"
                )
        from ccert.cmd_site import SITE_SETTINGS, site_settings

        site_settings(site)  # a one-line refusal if it is not a site directory
        config = site / SITE_SETTINGS
    try:
        chosen = set(Settings.env_values())
        if config is not None:
            chosen |= set(Settings.read_file(config))
        listen = (
            (f"tcp/127.0.0.1:{args.zenoh_port}",)
            if args.zenoh_port is not None
            else tuple(args.zenoh_listen)
            if args.zenoh_listen
            else None
        )
        flags: dict[str, Any] = {
            "database_url": args.db,
            "host": args.host,
            "port": args.port,
            "data_dir": None if args.data_dir is None else Path(args.data_dir),
            "zenoh_listen": listen,
            "zenoh_connect": tuple(args.zenoh_connect) if args.zenoh_connect else None,
            "zenoh_config": None if args.zenoh_config is None else Path(args.zenoh_config),
            "worker_zenoh_config": None if args.worker_config is None else Path(args.worker_config),
            "worker_lease_seconds": args.worker_lease,
            "workers": args.workers,
            "deployment": args.deployment,
        }
        chosen |= {k for k, v in flags.items() if v is not None}
        if site is not None:
            for key, value in (
                ("zenoh_config", site / "router.json5"),
                ("worker_zenoh_config", site / "worker.json5"),
                ("data_dir", site / "data"),
            ):
                if key not in chosen:
                    flags[key] = value
        if args.no_zenoh:
            flags.update(zenoh_listen=(), zenoh_connect=(), workers=0)
        else:
            if not chosen & {"zenoh_listen", "zenoh_connect"}:
                flags.update(
                    _zenoh_endpoints(flags["zenoh_config"] or Settings.load(config).zenoh_config)
                )
            if "workers" not in chosen:
                flags["workers"] = 0 if site is not None else DEFAULT_LOCAL_WORKERS
        settings = Settings.load(config, **flags)
        if settings.zenoh and settings.worker_log_dir is None:
            settings = _replace(settings, worker_log_dir=settings.data_dir / "logs")
    except ValueError as exc:
        raise SchemaError(f"settings: {exc}") from None
    if site is not None:
        check_site(settings)
    return settings


def check_site(settings: Any) -> list[str]:
    """``serve --site``: refuse (one line) what would run open or on an implicit database;
    return the warnings to print (SQLite, TLS off, a users file others can read)."""
    from ccert.cmd_site import check_router

    if settings.database_url is None:
        raise SchemaError(
            "--site needs an explicit database: --database-url "
            "postgresql+psycopg://USER@HOST/DB (or sqlite:////PATH/ccert.db for "
            "a trial), $CCERT_DATABASE_URL or database_url in the site's "
            "ccert.json"
        )
    if settings.zenoh_connect or not settings.zenoh_listen:
        raise SchemaError(
            "--site runs the site's router in this process: it needs listen "
            "endpoints and no --zenoh-connect"
        )
    if settings.zenoh_config is None:
        raise SchemaError("--site: no zenoh_config (the site's router.json5)")
    found = check_router(settings.zenoh_config, settings.deployment, settings.zenoh_listen)
    if settings.workers:
        cfg = settings.worker_zenoh_config
        if cfg is None or not os.access(cfg, os.R_OK):
            raise SchemaError(
                f"--workers {settings.workers}: the local workers' config "
                f"{cfg} (worker_zenoh_config, with the worker credential) is "
                "missing or unreadable"
            )
    notes = []
    if settings.url.startswith("sqlite"):
        notes.append(
            f"warning: SQLite database ({_shown_url(settings.url)}): fine for a "
            "trial; a site wants PostgreSQL (--database-url postgresql+psycopg://…)"
        )
    if not found["tls"]:
        notes.append(
            "warning: TLS off (no tls/ endpoint): passwords are checked, but the "
            "Zenoh traffic is not encrypted"
        )
    if found["users_file_loose"]:
        notes.append(
            f"warning: the users file {found['users_file']} is readable by others (chmod 600 it)"
        )
    return notes


def check_exposure(settings: Any, insecure: bool) -> str | None:
    """Refuse (one line) an in-process router listening beyond loopback without user/password
    authentication and TLS, unless ``insecure``; then return the warning to print.  The
    embedded default (no ``zenoh_config``) always authenticates (its own credentials)."""
    import json

    from ccert.service.zenoh_access import exposure

    if not settings.zenoh_listen:
        return None
    authenticated, tls = True, False
    if settings.zenoh_config is not None:
        import zenoh

        try:
            cfg = zenoh.Config.from_file(str(settings.zenoh_config))
        except zenoh.ZError as exc:
            raise SchemaError(
                f"--zenoh-config {settings.zenoh_config}: {str(exc).split(' at /')[0]}"
            ) from None

        def get(key: str) -> Any:
            return json.loads(cfg.get_json(key))

        authenticated = bool(get("transport/auth/usrpwd/dictionary_file"))
        tls = bool(get("transport/link/tls/listen_certificate"))
    try:
        return exposure(
            settings.zenoh_listen, authenticated=authenticated, tls=tls, insecure=insecure
        )
    except ValueError as exc:
        raise SchemaError(str(exc)) from None


def _zenoh_endpoints(config_file: Path | None) -> dict[str, tuple[str, ...]]:
    """No endpoint chosen: those of the Zenoh config file (a router listens, a client
    connects), else the embedded default router on 127.0.0.1:7447."""
    default: dict[str, tuple[str, ...]] = {"zenoh_listen": (f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}",)}
    if config_file is None:
        return default
    import json

    import zenoh

    try:
        cfg = zenoh.Config.from_file(str(config_file))
    except zenoh.ZError as exc:
        raise ValueError(f"--zenoh-config {config_file}: {str(exc).split(' at /')[0]}") from None
    if json.loads(cfg.get_json("mode")) == "client":
        got = tuple(json.loads(cfg.get_json("connect/endpoints")) or ())
        return {"zenoh_connect": got, "zenoh_listen": ()} if got else default
    listen = json.loads(cfg.get_json("listen/endpoints"))
    if isinstance(listen, dict):  # the per-mode form {"router": [...], "peer": [...]}
        listen = listen.get("router")
    return {"zenoh_listen": tuple(listen)} if listen else default


def _replace(settings: Any, **changes: Any) -> Any:
    import dataclasses

    return dataclasses.replace(settings, **changes)


def _prepare_database(settings: Any, upgrade_explicit: bool) -> str:
    """Migrate (the embedded SQLite default always, an explicit database on --upgrade),
    refuse a database not at the head, and create a team token."""
    from ccert.service.db.session import (
        DatabaseError,
        ensure_migrated,
        make_engine,
        make_session_factory,
        upgrade,
    )
    from ccert.service.tokens import create_token

    engine = None
    try:
        engine = make_engine(settings.url)
        if settings.database_url is None or upgrade_explicit:
            upgrade(engine)
        try:
            ensure_migrated(engine)
        except DatabaseError as exc:
            raise SchemaError(f"{exc} (or start with --upgrade)") from None
        return str(
            create_token(make_session_factory(engine), "team", "ccert serve", "cli:serve")["token"]
        )
    except DatabaseError as exc:
        raise SchemaError(str(exc)) from None
    finally:
        if engine is not None:
            engine.dispose()


def write_client_config(path: Path, url: str, token: str) -> None:
    """``{"url", "token"}`` readable by its owner only (it holds a bearer token)."""
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an existing file keeps its mode otherwise
        os.write(fd, (json.dumps({"url": url, "token": token}, indent=2) + "\n").encode())
    finally:
        os.close(fd)


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise SchemaError(f"cannot listen on {host}:{port}: {exc.strerror}") from None
    return sock


def cmd_serve(args: argparse.Namespace) -> dict[str, Any]:
    import signal

    # a SIGTERM / SIGINT before uvicorn takes the signals over (start-up takes seconds) is a
    # stop request too: nothing starts, or the server stops as soon as it has started
    pending: list[int] = []
    holder: dict[str, Any] = {}

    def early(sig: int, _frame: Any) -> None:
        pending.append(sig)
        if "server" in holder:
            holder["server"].should_exit = True

    previous = {s: signal.signal(s, early) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _serve(args, pending, holder)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _serve(args: argparse.Namespace, pending: list[int], holder: dict[str, Any]) -> dict[str, Any]:
    import signal

    import uvicorn

    from ccert.service.api import create_app
    from ccert.service.api.server import GRACEFUL_SECONDS
    from ccert.service.memory import limit_arenas

    limit_arenas()  # before the server's and Zenoh's threads exist (service/memory.py)
    settings = resolve_settings(args)
    notes = check_site(settings) if getattr(args, "site", None) is not None else None
    exposed = check_exposure(settings, bool(getattr(args, "insecure", False)))
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    creds = None
    if settings.zenoh_listen and settings.zenoh_config is None:
        from ccert.service.zenoh_access import ensure_local_credentials

        # the embedded router's own credentials and ACL (the same as a site's)
        creds = ensure_local_credentials(
            settings.data_dir.resolve() / "zenoh", settings.deployment, settings.zenoh_listen
        )
        settings = _replace(
            settings,
            zenoh_config=creds.router_file,
            worker_zenoh_config=settings.worker_zenoh_config or creds.worker_file,
        )
    if settings.worker_log_dir is not None:
        settings.worker_log_dir.mkdir(parents=True, exist_ok=True)
    token = _prepare_database(settings, args.upgrade)
    sock = _bind(settings.host, settings.port)
    port = int(sock.getsockname()[1])
    shown_host = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(settings.host, settings.host)
    url = f"http://[{shown_host}]:{port}" if ":" in shown_host else f"http://{shown_host}:{port}"
    client_json = settings.data_dir.resolve() / "client.json"
    write_client_config(client_json, url, token)

    err = sys.stderr
    print(f"ccert API: {url}/api/v1  (docs: {url}/docs, dashboard: {url}/)", file=err)
    print(f"team token: {token}", file=err)
    print(f"client config: {client_json}  (export CCERT_CONFIG={client_json})", file=err)
    print(f"database: {_shown_url(settings.url)}", file=err)
    if settings.zenoh:
        where = (
            f"router on {', '.join(settings.zenoh_listen)}"
            if settings.zenoh_listen
            else f"client of the router at {', '.join(settings.zenoh_connect)}"
        )
        print(
            f"zenoh: {where} (deployment {settings.deployment}), {settings.workers} local "
            f"workers (logs in {settings.worker_log_dir}); precompute jobs run on the "
            "workers",
            file=err,
        )
        if creds is not None:
            print(
                "zenoh: user/password authentication and access control on; remote workers: "
                f"ccert worker --config {creds.worker_file} --worker-id ID --token-file F "
                "(F from: ccert token create --role worker --label ID)",
                file=err,
            )
        if exposed is not None:
            print(exposed, file=err)
    else:
        print("zenoh: off; every job runs in this process", file=err)
    if notes is not None:
        print(
            f"site {args.site}: user/password authentication and access control on, TLS "
            f"{'on' if settings.zenoh_listen[0].startswith('tls/') else 'off'}, multicast "
            f"scouting off (router config {settings.zenoh_config})",
            file=err,
        )
        for note in notes:
            print(note, file=err)
    err.flush()

    out: dict[str, Any] = {"stopped": True, "url": url, "client_config": str(client_json)}
    try:
        if pending:
            out["signal"] = signal.Signals(pending[0]).name
            return out
        app = create_app(settings)
        server = holder["server"] = _make_server(
            uvicorn.Config(
                app, log_level="warning", lifespan="on", timeout_graceful_shutdown=GRACEFUL_SECONDS
            )
        )
        if pending:
            server.should_exit = True  # uvicorn then starts up and shuts down at once
        server.run(sockets=[sock])
    finally:
        sock.close()
    if not server.started:
        raise SchemaError(
            getattr(app.state, "startup_error", None)
            or "the coordinator did not start (see the log above)"
        )
    stopped_by = (
        server.stopped_by if server.stopped_by is not None else (pending[0] if pending else None)
    )
    if stopped_by is not None:
        out["signal"] = signal.Signals(stopped_by).name
    return out


def _shown_url(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def _server_class() -> Any:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn re-raises the stopping signal after its clean shutdown (so the process
        dies of it); we return normally and exit 0 instead."""

        stopped_by: int | None = None

        def handle_exit(self, sig: int, frame: Any) -> None:
            self.stopped_by = sig
            super().handle_exit(sig, frame)
            captured = getattr(self, "_captured_signals", None)
            if isinstance(captured, list):
                captured.clear()

    return Server


def _make_server(config: Any) -> Any:
    return _server_class()(config)
