"""``ccert.client.Client(url, token)``: a small HTTP client of the coordinator API for
test-team scripts (campaigns, next, upload, wait, decisions, certificate).

Errors from the API raise :class:`ApiError` with the status and the server's one-line
message.
"""

from __future__ import annotations

import time
from typing import Any

import httpx


class ApiError(RuntimeError):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(f"HTTP {status}: {message}")
        self.status, self.message = status, message


class Client:
    def __init__(self, url: str, token: str, *, timeout: float = 120.0) -> None:
        base = url.rstrip("/")
        if not base.endswith("/api/v1"):
            base += "/api/v1"
        self._http = httpx.Client(base_url=base, timeout=timeout,
                                  headers={"Authorization": f"Bearer {token}"})

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, path: str, **kw: Any) -> Any:
        r = self._http.request(method, path, **kw)
        if r.status_code >= 400:
            try:
                msg = str(r.json().get("error", r.text))
            except ValueError:
                msg = r.text
            raise ApiError(r.status_code, msg)
        return r.json()

    def create_campaign(self, spec: dict[str, Any]) -> int:
        return int(self._call("POST", "/campaigns", json=spec)["id"])

    def campaigns(self) -> list[dict[str, Any]]:
        return list(self._call("GET", "/campaigns"))

    def status(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}"))

    def wait_ready(self, campaign_id: int, timeout: float = 300.0,
                   poll: float = 0.2) -> dict[str, Any]:
        """Poll until the precomputation is over; raises ApiError if it failed."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.status(campaign_id)
            if st["status"] == "failed":
                raise ApiError(409, f"campaign {campaign_id} failed: {st['precompute']}")
            if st["status"] != "precomputing":
                return st
            if time.monotonic() > deadline:
                raise TimeoutError(f"campaign {campaign_id} still precomputing")
            time.sleep(poll)

    def next(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}/next"))

    def upload(self, campaign_id: int, result: dict[str, Any],
               idempotency_key: str | None = None) -> dict[str, Any]:
        headers = {} if idempotency_key is None else {"Idempotency-Key": idempotency_key}
        return dict(self._call("POST", f"/campaigns/{campaign_id}/tests", json=result,
                               headers=headers))

    def decisions(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}/decisions"))

    def certificate(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}/certificate"))


def upload_body(fact: Any, frf: Any | None = None,
                     evidence: dict[str, Any] | None = None) -> dict[str, Any]:
    """The POST /campaigns/{id}/tests body for a test fact (engine ``TestFact``).

    ``frf`` is the plant response the test revealed at the fact's points (complex
    array, ranking only); ``evidence`` what the bounds were derived from.
    """

    def arr(x: Any) -> list[Any] | None:
        return None if x is None else x.tolist()

    body: dict[str, Any] = {
        "controller_id": None, "b_lower": fact.b_lower, "b_upper": fact.b_upper,
        "kind": fact.kind, "stable": fact.stable, "band_lower": arr(fact.band_lower),
        "points": arr(fact.points), "point_upper": arr(fact.point_upper),
        "evidence": evidence or {}}
    if frf is not None:
        body["plant_frf"] = {"re": frf.real.tolist(), "im": frf.imag.tolist()}
    return body
