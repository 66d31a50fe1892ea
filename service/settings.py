"""Coordinator settings: a plain dataclass, filled from arguments or the environment.

Environment (all optional):

- ``CCERT_DATABASE_URL``  database URL (default: SQLite ``ccert.db`` under the data dir)
- ``CCERT_DATA_DIR``      data directory of the embedded default (default ``./ccert-data``)
- ``CCERT_ADMIN_TOKEN``   bootstrap admin token: stored (as its hash) at start-up if absent
- ``CCERT_MAX_BODY_BYTES`` request body limit (default 16 MiB; larger bodies get 413)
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
        }
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)  # type: ignore[arg-type]
