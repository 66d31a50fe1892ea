"""``ccert site init``: a site directory for ``ccert serve --site`` / ``ccert worker --site``.

    ccert site init DIR --deployment NAME [--host HOST ...] [--port N] [--bind ADDR]
                        [--database-url URL] [--no-tls]

writes, into a new directory DIR:

- ``ccert.json``       the coordinator's settings (deployment, router config, data dir, no local
  workers, and the database URL if given) — ``ccert serve --site DIR`` reads it
- ``router.json5``     the site router (deploy/zenoh/router-site.json5 for this deployment):
  TLS, user/password authentication, access control, no multicast scouting
- ``zenoh-users.txt``  ``coordinator`` and ``worker`` with generated passwords (mode 0600)
- ``worker.json5``     a worker's client config with the ``worker`` credential (mode 0600) —
  ``ccert worker --site DIR`` reads it and ``ccert.json``
- ``tls/``             a private CA and a router certificate for the ``--host`` names and
  127.0.0.1 (made with the ``openssl`` command; without one, the commands are printed and
  ``serve --site`` refuses to start until the files exist).  ``--no-tls``: plain TCP.

:func:`check_router` is what ``serve --site`` verifies before it starts: the users file, the
access-control list (enabled, default deny, the ``worker`` user confined to
``ccert/<deployment>/``), multicast scouting off, and with ``tls/`` endpoints the certificate
files — any missing or unreadable piece is a one-line refusal, never an open router.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shlex
import shutil
import socket
import stat
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ccert.schemas.documents import SchemaError
from ccert.service.zenoh_access import (
    USERS,
    endpoint,
    router_config_text,
    worker_config_text,
    write_secret,
)

SITE_SETTINGS = "ccert.json"
ROUTER_FILE = "router.json5"
WORKER_FILE = "worker.json5"
LAB_FILE = "lab.json5"
USERS_FILE = "zenoh-users.txt"
DEFAULT_PORT = 7447


def register(sub: Any) -> None:
    s = sub.add_parser(
        "site",
        help="make a site directory (Zenoh users, access control, "
        "TLS) for serve --site / worker --site",
    )
    ssub = s.add_subparsers(dest="site_command", required=True)
    i = ssub.add_parser("init", help="create a site directory")
    i.add_argument("dir", metavar="DIR", help="the site directory (must not exist or be empty)")
    i.add_argument(
        "--deployment", required=True, help="the deployment name: Zenoh keys ccert/<deployment>/"
    )
    i.add_argument(
        "--host",
        action="append",
        metavar="HOST",
        help="the coordinator's name as the workers reach it (repeatable; in the "
        "certificate; the first is the workers' connect endpoint; default: this "
        "host's name)",
    )
    i.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        metavar="N",
        help=f"the router's port (default {DEFAULT_PORT})",
    )
    i.add_argument(
        "--bind",
        default="0.0.0.0",
        metavar="ADDR",
        help="the router's listen address (default 0.0.0.0)",
    )
    i.add_argument(
        "--database-url",
        metavar="URL",
        help="written into ccert.json (else give serve --database-url)",
    )
    i.add_argument(
        "--no-tls",
        action="store_true",
        help="plain TCP (authentication and access control stay on; the traffic is not encrypted)",
    )
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_site_init, human=_print_init)
    from ccert.cmd_site_key import register as register_key

    register_key(ssub)


# --------------------------------------------------------------------------- init


def openssl_commands(tls_dir: Path, hosts: Sequence[str]) -> list[list[str]]:
    """The openssl commands (run in ``tls_dir``) making ca.pem/ca.key and router.pem/.key."""
    names = [f"IP:{h}" if _is_ip(h) else f"DNS:{h}" for h in hosts]
    if "IP:127.0.0.1" not in names:
        names.append("IP:127.0.0.1")  # the local workers of `serve --site --workers N`
    ext = (
        f"subjectAltName={','.join(names)}\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth\n"
    )
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    return [
        [
            "openssl",
            "req",
            "-x509",
            *ec,
            "-days",
            "3650",
            "-subj",
            "/CN=ccert site CA",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
        ],
        [
            "openssl",
            "req",
            *ec,
            "-subj",
            f"/CN={hosts[0]}",
            "-keyout",
            "router.key",
            "-out",
            "router.csr",
        ],
        ["sh", "-c", f"printf {shlex.quote(ext)} > ext.cnf"],
        [
            "openssl",
            "x509",
            "-req",
            "-in",
            "router.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "825",
            "-extfile",
            "ext.cnf",
            "-out",
            "router.pem",
        ],
        ["chmod", "600", "ca.key", "router.key"],
    ]


def _is_ip(host: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def cmd_site_init(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.schemas.messages import check_key_chunk

    try:
        check_key_chunk(args.deployment, "--deployment")
    except ValueError as exc:
        raise SchemaError(str(exc)) from None
    if not 1 <= args.port <= 65535:
        raise SchemaError(f"--port: {args.port} is not a TCP port")
    hosts = list(args.host or [socket.getfqdn() or "localhost"])
    for h in hosts:
        if not h or any(c in h for c in "/, \"'"):
            raise SchemaError(f"--host: {h!r} is not a host name or address")
    site = Path(args.dir).absolute()
    if site.exists() and (not site.is_dir() or any(site.iterdir())):
        raise SchemaError(
            f"{site}: exists and is not an empty directory (a site is made "
            "once; remove it or choose another)"
        )
    try:
        site.mkdir(parents=True, exist_ok=True)
        os.chmod(site, 0o700)
        return _init(site, args, hosts)
    except OSError as exc:
        raise SchemaError(f"{site}: {exc.strerror or exc}") from None


def _init(site: Path, args: argparse.Namespace, hosts: list[str]) -> dict[str, Any]:
    dep = args.deployment
    tls = not args.no_tls
    proto = "tls" if tls else "tcp"
    passwords = {u: secrets.token_urlsafe(24) for u in USERS}
    users = site / USERS_FILE
    write_secret(users, "".join(f"{u}:{p}\n" for u, p in passwords.items()))

    tls_dir = site / "tls"
    made_certs, commands = False, openssl_commands(tls_dir, hosts)
    if tls:
        tls_dir.mkdir(mode=0o700, exist_ok=True)
        if shutil.which("openssl") is not None:
            for cmd in commands:
                p = subprocess.run(cmd, cwd=tls_dir, capture_output=True, text=True)
                if p.returncode != 0:
                    last = (p.stderr.strip().splitlines() or ["failed"])[-1]
                    raise SchemaError(f"{' '.join(cmd[:3])}: {last}")
            for f in ("router.csr", "ext.cnf", "ca.srl"):
                (tls_dir / f).unlink(missing_ok=True)
            made_certs = True

    router = site / ROUTER_FILE
    router.write_text(
        router_config_text(
            deployment=dep,
            listen=[endpoint(proto, args.bind, args.port)],
            users_file=users,
            tls_cert=tls_dir / "router.pem" if tls else None,
            tls_key=tls_dir / "router.key" if tls else None,
            hosts=hosts,
            origin=f"written by `ccert site init`; standalone: zenohd -c {router}",
        )
    )
    os.chmod(router, 0o644)
    worker, lab = site / WORKER_FILE, site / LAB_FILE
    ca_note = " and tls/ca.pem" if tls else ""
    for user, path, usage, origin in (
        (
            "worker",
            worker,
            f"--site {site} --worker-id ID --token-file F   (or --config {worker})",
            f"on another machine copy ccert.json, worker.json5{ca_note}",
        ),
        (
            "lab",
            lab,
            f"--config {lab} --deployment {dep} --token-file F …",
            f"on the lab's machine copy lab.json5{ca_note}",
        ),
    ):
        write_secret(
            path,
            worker_config_text(
                deployment=dep,
                connect=[endpoint(proto, hosts[0], args.port)],
                password=passwords[user],
                ca=tls_dir / "ca.pem" if tls else None,
                usage=usage,
                origin=f"written by `ccert site init`; {origin}",
                user=user,
            ),
        )
    settings: dict[str, Any] = {
        "deployment": dep,
        "zenoh_config": str(router),
        "worker_zenoh_config": str(worker),
        "workers": 0,
        "data_dir": str(site / "data"),
    }
    if args.database_url:
        settings["database_url"] = args.database_url
    from ccert.cmd_site_key import init_site_key

    signing_key = init_site_key(site)  # signs the certificates of `serve --site`
    settings["signing_key"] = signing_key["signing_key"]
    settings_file = site / SITE_SETTINGS
    write_secret(settings_file, json.dumps(settings, indent=2) + "\n")
    out: dict[str, Any] = {
        "site": str(site),
        "deployment": dep,
        "settings": str(settings_file),
        "router_config": str(router),
        "users_file": str(users),
        "worker_config": str(worker),
        "tls": tls,
        "tls_dir": str(tls_dir) if tls else None,
        "certificates_made": made_certs,
        "database_url_set": bool(args.database_url),
        "worker_endpoint": endpoint(proto, hosts[0], args.port),
    }
    if tls and not made_certs:
        out["openssl_commands"] = [shlex.join(c) for c in commands]
    out["signing_key"] = signing_key
    return out


def _print_init(out: dict[str, Any]) -> None:
    site = out["site"]
    print(f"site {out['deployment']!r} in {site}:")
    for label, key in (
        ("settings", "settings"),
        ("router config", "router_config"),
        ("users (coordinator, worker; 0600)", "users_file"),
        ("worker config (0600)", "worker_config"),
    ):
        print(f"  {label}: {out[key]}")
    if not out["tls"]:
        print("  TLS: off (--no-tls): passwords are checked, the traffic is not encrypted")
    elif out["certificates_made"]:
        print(
            f"  TLS: CA and router certificate in {out['tls_dir']} (copy ca.pem, never "
            "ca.key, to the worker machines)"
        )
    else:
        print(f"  TLS: no openssl here; make the certificates in {out['tls_dir']} with:")
        for c in out["openssl_commands"]:
            print(f"      {c}")
    key = out["signing_key"]
    print(
        f"  certificate signing key (0600): {key['signing_key']}, fingerprint "
        f"{key['fingerprint']}; its public key: ccert site key --site {site}"
    )
    db = "" if out["database_url_set"] else " --database-url postgresql+psycopg://…"
    print(f"start the coordinator:  ccert serve --site {site}{db} --upgrade")
    print(
        f"start a worker:         ccert worker --site {site}   (connects to "
        f"{out['worker_endpoint']})"
    )


# --------------------------------------------------------------------------- checks


def _readable(path: Any, what: str, where: Path) -> Path:
    if not isinstance(path, str) or not path:
        raise SchemaError(f"{where}: no {what} configured")
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise SchemaError(f"{what} {p} (from {where}): {exc.strerror}") from None
    return p


def read_users(path: Path, where: Path) -> dict[str, str]:
    from ccert.service.zenoh_access import read_users as read

    try:
        return read(path)
    except ValueError as exc:
        raise SchemaError(f"{exc} (from {where})") from None


def check_router(config_file: Path, deployment: str, listen: Sequence[str]) -> dict[str, Any]:
    """Refuse (SchemaError, one line) a site router config that would run open: no readable
    users file, no access control with default deny, a ``worker`` user with rights outside
    ``ccert/<deployment>/``, multicast scouting on, or ``tls/`` endpoints (or TLS
    certificates) without readable certificate files.  Returns what it found."""
    import zenoh

    try:
        cfg = zenoh.Config.from_file(str(config_file))
    except zenoh.ZError as exc:
        raise SchemaError(f"{config_file}: {str(exc).split(' at /')[0]}") from None

    def get(key: str) -> Any:
        return json.loads(cfg.get_json(key))

    if get("mode") != "router":
        raise SchemaError(f'{config_file}: --site needs a router config (mode: "router")')
    if get("scouting/multicast/enabled") is not False:
        raise SchemaError(
            f"{config_file}: multicast scouting must be off for --site "
            "(scouting: { multicast: { enabled: false } })"
        )
    users_file = _readable(
        get("transport/auth/usrpwd/dictionary_file"),
        "users file (transport/auth/usrpwd/dictionary_file)",
        config_file,
    )
    users = read_users(users_file, config_file)
    loose = stat.S_IMODE(users_file.stat().st_mode) & 0o077
    acl = get("access_control") or {}
    if acl.get("enabled") is not True or acl.get("default_permission") != "deny":
        raise SchemaError(
            f'{config_file}: --site needs access_control enabled with default_permission "deny"'
        )
    prefix = f"ccert/{deployment}/"
    subjects = {s.get("id"): s for s in acl.get("subjects") or []}
    rules = {r.get("id"): r for r in acl.get("rules") or []}
    worker_rules = 0
    for pol in acl.get("policies") or []:
        if not any(
            "worker" in (subjects.get(s) or {}).get("usernames", [])
            for s in pol.get("subjects", [])
        ):
            continue
        for rid in pol.get("rules", []):
            worker_rules += 1
            rule = rules.get(rid) or {}
            outside = [k for k in rule.get("key_exprs", []) if not k.startswith(prefix)]
            if rule.get("permission") == "allow" and outside:
                raise SchemaError(
                    f"{config_file}: access-control rule {rid!r} gives the "
                    f"worker user {outside[0]!r}, outside {prefix} (the "
                    f"deployment {deployment!r})"
                )
    if not worker_rules:
        raise SchemaError(
            f"{config_file}: the access-control list has no rules for the "
            "worker user (its workers could do nothing)"
        )
    if "worker" not in users:
        raise SchemaError(f"users file {users_file}: no worker user")
    tls_keys = ("listen_certificate", "listen_private_key", "root_ca_certificate")
    tls_cfg = get("transport/link/tls") or {}
    tls_eps = [e for e in listen if e.startswith("tls/")]
    certs = {k: tls_cfg.get(k) for k in tls_keys if tls_cfg.get(k)}
    if certs and len(tls_eps) != len(listen):
        plain = next(e for e in listen if not e.startswith("tls/"))
        raise SchemaError(
            f"{config_file} configures TLS certificates but the router would "
            f"also listen on {plain} (use tls/ endpoints)"
        )
    if tls_eps:
        for k in tls_keys[:2]:
            _readable(tls_cfg.get(k), f"TLS {k} (transport/link/tls/{k})", config_file)
        if "root_ca_certificate" in certs:
            _readable(certs["root_ca_certificate"], "TLS root_ca_certificate", config_file)
    return {
        "users_file": str(users_file),
        "users": sorted(users),
        "users_file_loose": bool(loose),
        "tls": bool(tls_eps),
    }


def site_settings(site: Path) -> dict[str, Any]:
    """The site's ``ccert.json`` (settings), with a one-line refusal if it is unreadable."""
    from ccert.service.settings import Settings

    if not site.is_dir():
        raise SchemaError(
            f"--site {site}: no such directory (make one with ccert site init "
            f"{site} --deployment NAME)"
        )
    f = site / SITE_SETTINGS
    if not f.is_file():
        raise SchemaError(
            f"--site {site}: no {SITE_SETTINGS} (not a site directory; make one "
            f"with ccert site init)"
        )
    try:
        values = Settings.read_file(f)
    except ValueError as exc:
        raise SchemaError(f"--site: {exc}") from None
    if not values.get("deployment"):
        raise SchemaError(f"{f}: no deployment")
    return values
