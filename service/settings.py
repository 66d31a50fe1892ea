"""Coordinator settings: a plain dataclass, filled from arguments or the environment.

Environment (all optional):

- ``CCERT_DATABASE_URL``  database URL (default: SQLite ``ccert.db`` under the data dir)
- ``CCERT_DATA_DIR``      data directory of the embedded default (default ``./ccert-data``)
- ``CCERT_ADMIN_TOKEN``   bootstrap admin token: stored (as its hash) at start-up if absent
- ``CCERT_MAX_BODY_BYTES`` request body limit (default 16 MiB; larger bodies get 413)
- ``CCERT_ZENOH_LISTEN``  comma-separated Zenoh endpoints of an in-process router serving
  campaign jobs to workers (e.g. ``tcp/127.0.0.1:7447``); set, the embedded precompute
  thread is off
- ``CCERT_WORKERS``       local worker processes to start against that router (default 0)
- ``CCERT_DEPLOYMENT``    Zenoh key prefix ``ccert/<deployment>/`` (default ``default``)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_DATA_DIR = "ccert-data"
DEFAULT_MAX_BODY_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class Settings:
    database_url: str | None = None
    data_dir: Path = field(default_factory=lambda: Path(DEFAULT_DATA_DIR))
    admin_token: str | None = None
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    # embedded: the coordinator runs the precomputation and the exact facts in-process
    # (a background thread over the same durable job rows that remote workers would claim)
    embedded: bool = True
    n_bands: int = 24  # band partition of the frequency-wise test facts (as run_campaign)
    # Zenoh workers: an in-process router + Dispatcher on these endpoints, and ``workers``
    # local worker processes.  Set, the precompute jobs are left to the workers (no embedded
    # background thread); the exact gaps / κ bands a request needs are still computed in the
    # request thread unless a worker claims them first.
    zenoh_listen: tuple[str, ...] = ()
    workers: int = 0
    deployment: str = "default"
    worker_lease_seconds: float = 300.0  # the workers send no heartbeats: a long lease
    worker_log_dir: Path | None = None  # per-worker log files (default: inherit stderr)

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError("workers must be ≥ 0")
        if self.workers and not self.zenoh_listen:
            raise ValueError("local workers need a Zenoh listen endpoint (zenoh_listen)")

    @property
    def zenoh(self) -> bool:
        return bool(self.zenoh_listen)

    @property
    def url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'ccert.db').resolve()}"

    @classmethod
    def from_env(cls, **overrides: object) -> Settings:
        env = os.environ
        values: dict[str, object] = {
            "database_url": env.get("CCERT_DATABASE_URL") or None,
            "data_dir": Path(env.get("CCERT_DATA_DIR") or DEFAULT_DATA_DIR),
            "admin_token": env.get("CCERT_ADMIN_TOKEN") or None,
            "max_body_bytes": int(env.get("CCERT_MAX_BODY_BYTES") or DEFAULT_MAX_BODY_BYTES),
            "zenoh_listen": tuple(e.strip() for e in
                                  (env.get("CCERT_ZENOH_LISTEN") or "").split(",") if e.strip()),
            "workers": int(env.get("CCERT_WORKERS") or 0),
            "deployment": env.get("CCERT_DEPLOYMENT") or "default",
        }
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)  # type: ignore[arg-type]
