"""Zenoh credentials and the router's access-control list: one definition for the embedded
default (``ccert serve``: :func:`ensure_local_credentials` under the data directory) and
site mode (``ccert site init``: cli/cmd_site.py writes the same text into the site).

The router (:func:`router_config_text`) requires user/password authentication (a users
dictionary file) and applies a default-deny ACL: the ``worker`` user may only query its
deployment's claim, result and heartbeat keys (and receive the replies) and declare its
liveliness token.  It cannot subscribe, put, declare a queryable (so it cannot intercept
claims) nor list the workers (no liveliness subscriber or query).  A query's reply goes only
to its querier, so a worker sees only the payloads of the jobs it claimed.  The
``coordinator`` user (an external coordinator session, deploy/zenoh/coordinator.json5) may do
everything under the deployment.  Measured on eclipse-zenoh 1.10.2 from Python: a client
without a listed pair is refused when it opens its session; the ACL drops a worker's
declarations silently.

Exposure (:func:`exposure`): a router listening beyond loopback without authentication and
TLS is refused unless the operator says ``--insecure``.
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "USERS",
    "LocalCredentials",
    "endpoint",
    "ensure_local_credentials",
    "exposure",
    "is_loopback",
    "loopback_of",
    "read_users",
    "router_config_text",
    "worker_config_text",
    "write_secret",
]

USERS = ("coordinator", "worker", "lab")

_ROUTER_TEMPLATE = """\
// The Zenoh router of deployment {deployment!r} ({origin}; the same access-control list
// as deploy/zenoh/router-site.json5).
{{
  mode: "router",
  listen: {{ endpoints: {listen} }},
  scouting: {{
    multicast: {{ enabled: false }},
    gossip: {{ enabled: false }},
  }},
  transport: {{
    // no shared-memory transport: a killed local client's SHM pool (16 MB) stays mapped here
    shared_memory: {{ enabled: false }},
{tls}    auth: {{
      // one `user:password` per line; a client without a listed pair cannot open a session
      usrpwd: {{ dictionary_file: {users} }},
    }},
  }},
  // Everything not allowed below is denied.  A `worker` may only query the claim, result
  // and heartbeat keys of its deployment (and receive the replies) and declare its
  // liveliness token; a `lab` may only query the live-test key (ccert lab run); the
  // `coordinator` user may do everything under the deployment.
  access_control: {{
    enabled: true,
    default_permission: "deny",
    rules: [
      {{
        id: "worker-queries",
        permission: "allow",
        flows: ["ingress"],
        messages: ["query"],
        key_exprs: {worker_keys},
      }},
      {{
        id: "worker-replies",
        permission: "allow",
        flows: ["egress"],
        messages: ["reply"],
        key_exprs: {worker_keys},
      }},
      {{
        id: "worker-liveliness",
        permission: "allow",
        flows: ["ingress"],
        messages: ["liveliness_token"],
        key_exprs: ["ccert/{deployment}/workers/*"],
      }},
      {{
        id: "lab-queries",
        permission: "allow",
        flows: ["ingress"],
        messages: ["query"],
        key_exprs: {lab_keys},
      }},
      {{
        id: "lab-replies",
        permission: "allow",
        flows: ["egress"],
        messages: ["reply"],
        key_exprs: {lab_keys},
      }},
      {{
        id: "coordinator-all",
        permission: "allow",
        flows: ["ingress", "egress"],
        messages: ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                   "reply", "liveliness_token", "declare_liveliness_subscriber",
                   "liveliness_query"],
        key_exprs: ["ccert/{deployment}/**"],
      }},
    ],
    subjects: [
      {{ id: "workers", usernames: ["worker"] }},
      {{ id: "coordinators", usernames: ["coordinator"] }},
      {{ id: "labs", usernames: ["lab"] }},
    ],
    policies: [
      {{ rules: ["worker-queries", "worker-replies", "worker-liveliness"],
        subjects: ["workers"] }},
      {{ rules: ["coordinator-all"], subjects: ["coordinators"] }},
      {{ rules: ["lab-queries", "lab-replies"], subjects: ["labs"] }},
    ],
  }},
}}
"""

_ROUTER_TLS = """\
    link: {{
      tls: {{
        // the router's certificate (its subjectAltName names {hosts} and 127.0.0.1)
        listen_certificate: {cert},
        listen_private_key: {key},
      }},
    }},
"""

_CLIENT_TEMPLATE = """\
// A {user} of deployment {deployment!r} ({origin}):
//     {usage}
// It holds the `{user}` password: keep it mode 0600.  {token_note}
{{
  mode: "client",
  connect: {{
    endpoints: {connect},
    timeout_ms: 1000,
    exit_on_failure: false,
    retry: {{ period_init_ms: 100, period_max_ms: 2000, period_increase_factor: 2 }},
  }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    // no shared-memory transport (docs/zenoh-queue.md): pools of killed peers stay mapped
    shared_memory: {{ enabled: false }},
    link: {{
{tls}      // how soon the router drops the liveliness token of a hung (stopped) worker (ms)
      tx: {{ lease: 10000 }},
    }},
    auth: {{ usrpwd: {{ user: {user_json}, password: {password} }} }},
  }},
}}
"""


def write_secret(path: Path, text: str) -> None:
    """``text`` into ``path``, readable by its owner only (an existing file is made 0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def endpoint(proto: str, host: str, port: int) -> str:
    return f"{proto}/[{host}]:{port}" if ":" in host else f"{proto}/{host}:{port}"


def router_config_text(
    *,
    deployment: str,
    listen: Sequence[str],
    users_file: str | os.PathLike[str],
    tls_cert: str | os.PathLike[str] | None = None,
    tls_key: str | os.PathLike[str] | None = None,
    hosts: Sequence[str] = (),
    origin: str = "written by ccert",
) -> str:
    """The router's JSON5 config: usrpwd authentication, the ACL, no scouting; TLS with
    ``tls_cert`` / ``tls_key``."""
    j = json.dumps
    tls = ""
    if tls_cert is not None and tls_key is not None:
        tls = _ROUTER_TLS.format(
            hosts=", ".join(hosts) or "the router's host",
            cert=j(str(tls_cert)),
            key=j(str(tls_key)),
        )
    return _ROUTER_TEMPLATE.format(
        deployment=deployment,
        origin=origin,
        listen=j(list(listen)),
        users=j(str(users_file)),
        worker_keys=j([f"ccert/{deployment}/{k}" for k in ("claim", "result", "heartbeat")]),
        lab_keys=j([f"ccert/{deployment}/lab"]),
        tls=tls,
    )


_TOKEN_NOTES = {
    "worker": "Each worker also needs its own API\n// token (ccert token create --role worker "
    "--label ID; --token-file or $CCERT_WORKER_TOKEN).",
    "lab": "Each lab also needs its own API token\n// (a team token of its project: ccert "
    "token create --role team --project P --label LAB).",
}


def worker_config_text(
    *,
    deployment: str,
    connect: Sequence[str],
    password: str,
    ca: str | os.PathLike[str] | None = None,
    usage: str = "--config THIS-FILE",
    origin: str = "written by ccert",
    user: str = "worker",
) -> str:
    """A worker's (or, with ``user="lab"``, a lab's) JSON5 client config with that Zenoh
    credential (and the CA); ``usage`` is the command line that uses it, after the
    command name."""
    j = json.dumps
    tls = f"      tls: {{ root_ca_certificate: {j(str(ca))} }},\n" if ca is not None else ""
    command = "ccert worker" if user == "worker" else "ccert lab run"
    return _CLIENT_TEMPLATE.format(
        user=user,
        user_json=j(user),
        token_note=_TOKEN_NOTES[user],
        deployment=deployment,
        origin=origin,
        usage=f"{command} {usage}",
        connect=j(list(connect)),
        tls=tls,
        password=j(password),
    )


def read_users(path: Path) -> dict[str, str]:
    """``user:password`` lines; ValueError names the first bad line."""
    users: dict[str, str] = {}
    for k, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"users file {path}, line {k}: not user:password")
        users[user] = password
    if not users:
        raise ValueError(f"users file {path} is empty")
    return users


# --------------------------------------------------------------------------- exposure


def _host_of(ep: str) -> tuple[str, str]:
    """(protocol, host) of a Zenoh endpoint like ``tcp/127.0.0.1:7447#iface=lo``."""
    proto, _, rest = ep.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        return proto, rest[1:].split("]", 1)[0]
    return proto, rest.rsplit(":", 1)[0]


def is_loopback(ep: str) -> bool:
    """Whether ``ep`` is reachable from this machine only (a loopback address or a unix
    socket)."""
    proto, host = _host_of(ep)
    if proto.startswith("unixsock"):
        return True
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name, or an unspecified address (0.0.0.0, ::) is not


def loopback_of(ep: str) -> str:
    """The endpoint a local client uses to reach a router listening on ``ep``."""
    return ep.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def exposure(
    listen: Sequence[str], *, authenticated: bool, tls: bool, insecure: bool
) -> str | None:
    """None if the router's exposure is acceptable; else a warning (``insecure``) — or
    ValueError with the one-line refusal."""
    outside = [ep for ep in listen if not is_loopback(ep)]
    if not outside:
        return None
    tls_eps = all(_host_of(ep)[0] in ("tls", "quic") for ep in outside)
    if authenticated and tls and tls_eps:
        return None
    missing = " and ".join(
        w for w, ok in (("authentication", authenticated), ("TLS", tls and tls_eps)) if not ok
    )
    what = f"the Zenoh router would listen on {outside[0]} (beyond loopback) without {missing}"
    if not insecure:
        raise ValueError(
            f"{what}: use a site (ccert site init DIR; ccert serve --site DIR), or "
            "listen on 127.0.0.1, or give --insecure"
        )
    return f"warning: --insecure: {what}; anyone on the network can read the traffic"


# --------------------------------------------------------------------------- embedded default


@dataclass(frozen=True)
class LocalCredentials:
    """The embedded default's Zenoh files (all 0600) in one directory."""

    users_file: Path
    router_file: Path
    worker_file: Path
    lab_file: Path


def ensure_local_credentials(
    directory: Path, deployment: str, listen: Sequence[str]
) -> LocalCredentials:
    """The users file (kept across restarts, so remote workers' configs stay valid), and the
    router and worker configs for ``listen`` (rewritten each time) under ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    users_file = directory / "zenoh-users.txt"
    try:
        users = read_users(users_file)
    except (OSError, ValueError):
        users = {}
    if any(u not in users for u in USERS):
        # only the missing users get a password (a file from before the `lab` user keeps
        # the others, so remote workers' configs stay valid)
        users = {u: users.get(u) or secrets.token_urlsafe(24) for u in USERS}
        write_secret(users_file, "".join(f"{u}:{p}\n" for u, p in users.items()))
    else:
        os.chmod(users_file, 0o600)
    router = directory / "router.json5"
    write_secret(
        router,
        router_config_text(
            deployment=deployment,
            listen=listen,
            users_file=users_file,
            origin="the embedded router of ccert serve",
        ),
    )
    worker, lab = directory / "worker.json5", directory / "lab.json5"
    for user, path, usage in (
        (
            "worker",
            worker,
            f"--config {worker} --deployment {deployment} --worker-id ID --token-file F",
        ),
        ("lab", lab, f"--config {lab} --deployment {deployment} --token-file F …"),
    ):
        write_secret(
            path,
            worker_config_text(
                deployment=deployment,
                connect=[loopback_of(listen[0])],
                password=users[user],
                usage=usage,
                origin="the embedded router of ccert serve",
                user=user,
            ),
        )
    return LocalCredentials(users_file, router, worker, lab)
