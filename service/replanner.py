"""Re-plan a campaign as soon as a test's estimate commits, so its decisions are stored then.

An uploaded raw record is estimated by a job (a Zenoh worker, or the embedded executor);
the certify/reject decisions that estimate proves must be in the database when the job
commits, not only when someone next asks for a plan (``GET /next``).  The transaction that
stores the estimate calls :meth:`Replanner.mark` after it commits; a background thread runs
the campaign's plan, which stores its decisions (``CampaignService._plan``).  Planning is
idempotent (decisions are stored once), so a repeated or lost mark is harmless: the next
plan request stores the same decisions.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger("ccert.replanner")


class Replanner:
    def __init__(self, plan: Callable[[int], object]) -> None:
        self._plan = plan
        self._pending: set[int] = set()
        self._cv = threading.Condition()
        self._stopping = False
        self._busy: int | None = None  # the campaign being planned
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="ccert-replanner", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None

    def mark(self, campaign_id: int) -> None:
        """Plan ``campaign_id`` again soon (after the marking transaction committed)."""
        with self._cv:
            self._pending.add(campaign_id)
            self._cv.notify_all()

    def settled(self, campaign_id: int) -> bool:
        """Whether ``campaign_id`` has no re-plan pending or running now (never waits)."""
        with self._cv:
            return self._thread is None or (
                campaign_id not in self._pending and self._busy != campaign_id
            )

    def settle(self, campaign_id: int, timeout: float = 60.0) -> bool:
        """Wait until ``campaign_id`` has no re-plan pending or running (readers call this,
        so what they read includes the decisions of every committed estimate); False on
        timeout.  Without a running thread there is nothing to wait for."""
        with self._cv:
            if self._thread is None:
                return True
            return self._cv.wait_for(
                lambda: campaign_id not in self._pending and self._busy != campaign_id, timeout
            )

    def _loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._pending or self._stopping)
                if self._stopping:
                    return
                cid = self._pending.pop()
                self._busy = cid
            try:
                self._plan(cid)
            except Exception:  # the next plan request retries; never kill the thread
                log.exception("re-planning campaign %d after an estimate failed", cid)
            finally:
                with self._cv:
                    self._busy = None
                    self._cv.notify_all()
