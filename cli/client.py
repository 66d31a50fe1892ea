"""``ccert.client.Client(url, token)``: a small HTTP client of the coordinator API for
test-team scripts (campaigns, next, upload, wait, decisions, jobs, workers, certificate).

Failures raise :class:`ClientError` subclasses with a one-line message: :class:`ApiError`
(the server refused: its status and one-line ``error``), :class:`Unreachable` (no answer)
and :class:`WaitTimeout`.  ``exit_code`` is what the ``ccert`` CLI exits with for each.
The older methods return the decoded JSON; the inspection methods return the typed models
of :mod:`ccert.schemas.api`.  httpx is imported on first use, so importing this module
(the CLI does, for the error types) stays cheap.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import BaseModel, ValidationError

from ccert.schemas.api import (
    CampaignCreated,
    Decisions,
    JobList,
    ProjectInfo,
    ProjectList,
    TokenCreated,
    TokenInfo,
    TokenList,
    WorkerList,
)
from ccert.schemas.documents import format_validation_error

# ccert.client's public errors, re-exported (defined apart: the CLI names them at start-up)
from .client_errors import EXIT_REFUSED as EXIT_REFUSED
from .client_errors import EXIT_TIMEOUT as EXIT_TIMEOUT
from .client_errors import EXIT_UNAVAILABLE as EXIT_UNAVAILABLE
from .client_errors import ApiError as ApiError
from .client_errors import ClientError as ClientError
from .client_errors import Unreachable as Unreachable
from .client_errors import WaitTimeout as WaitTimeout

if TYPE_CHECKING:
    import httpx

    from ccert.schemas.lab_stream import LiveView
    from ccert.schemas.report import ReportData

M = TypeVar("M", bound=BaseModel)


def _first_line(text: str) -> str:
    lines = text.strip().splitlines()
    return lines[0][:300] if lines else ""


class Client:
    def __init__(self, url: str, token: str, *, timeout: float = 120.0) -> None:
        import httpx

        base = url.rstrip("/")
        if not base.endswith("/api/v1"):
            base += "/api/v1"
        self.base_url = base
        self._http: httpx.Client = httpx.Client(
            base_url=base, timeout=timeout, headers={"Authorization": f"Bearer {token}"}
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, path: str, **kw: Any) -> Any:
        import httpx

        try:
            r = self._http.request(method, path, **kw)
        except httpx.TimeoutException:
            raise Unreachable(
                f"{method} {self.base_url}{path}: no answer within {self._http.timeout.read} s"
            ) from None
        except httpx.TransportError as exc:
            why = _first_line(str(exc)) or type(exc).__name__
            raise Unreachable(f"cannot reach the coordinator at {self.base_url}: {why}") from None
        if r.status_code >= 400:
            try:
                body = r.json()
                msg = str(body.get("error", r.text)) if isinstance(body, dict) else r.text
            except ValueError:
                msg = r.text
            raise ApiError(r.status_code, _first_line(msg) or r.reason_phrase)
        try:
            return r.json()
        except ValueError:
            raise Unreachable(
                f"{method} {self.base_url}{path}: the reply is not JSON "
                f"(HTTP {r.status_code}): is this a ccert coordinator?"
            ) from None

    def _typed(self, model: type[M], path: str, params: dict[str, Any] | None = None) -> M:
        data = self._call(
            "GET", path, params={k: v for k, v in (params or {}).items() if v is not None}
        )
        return self._model(model, data, f"GET {path}")

    @staticmethod
    def _model(model: type[M], data: Any, what: str) -> M:
        try:
            return model.model_validate(data)
        except ValidationError as exc:
            raise Unreachable(format_validation_error(exc, f"{what}: unexpected reply")) from None

    # ------------------------------------------------------------------ campaigns

    def create_campaign(self, spec: dict[str, Any]) -> int:
        return int(self._call("POST", "/campaigns", json=spec)["id"])

    def create(self, spec: dict[str, Any], project: str | None = None) -> CampaignCreated:
        """Create a campaign; the whole typed reply (``create_campaign`` gives the id).
        ``project``: admin only, the project that owns it (default ``default``; a team
        token's campaigns are its project's)."""
        params = {} if project is None else {"project": project}
        return self._model(
            CampaignCreated,
            self._call("POST", "/campaigns", json=spec, params=params),
            "POST /campaigns",
        )

    def campaigns(self) -> list[dict[str, Any]]:
        return list(self._call("GET", "/campaigns"))

    def status(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}"))

    def wait_ready(
        self, campaign_id: int, timeout: float = 300.0, poll: float = 0.2
    ) -> dict[str, Any]:
        """Poll until the precomputation is over; raises ApiError if it failed."""
        return self._wait(
            campaign_id, lambda s: s != "precomputing", "still precomputing", timeout, poll
        )

    def wait_done(
        self, campaign_id: int, timeout: float = 300.0, poll: float = 0.5
    ) -> dict[str, Any]:
        """Poll until every controller is decided (someone else uploads the tests)."""
        return self._wait(campaign_id, lambda s: s == "done", "not done", timeout, poll)

    def _wait(
        self, campaign_id: int, ok: Callable[[str], bool], what: str, timeout: float, poll: float
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            st = self.status(campaign_id)
            if st["status"] == "failed":
                pre = st.get("precompute") or {}
                raise ApiError(409, f"campaign {campaign_id} failed: {pre.get('error') or pre}")
            if ok(st["status"]):
                return st
            if time.monotonic() > deadline:
                raise WaitTimeout(
                    f"campaign {campaign_id} {what} after {timeout:g} s (status {st['status']})"
                )
            time.sleep(poll)

    def next(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}/next"))

    def live(self, campaign_id: int) -> LiveView:
        """The campaign's live tests now (``GET /campaigns/{id}/live``)."""
        from ccert.schemas.lab_stream import LiveView

        return self._typed(LiveView, f"/campaigns/{campaign_id}/live")

    def live_events(self, campaign_id: int, timeout: float | None = None) -> Iterator[LiveView]:
        """The live view at once and after every change (Server-Sent Events), until the
        connection closes or ``timeout`` seconds pass.  The server sends a keep-alive
        comment every 15 s, so a silence of 30 s means it is gone."""
        import httpx

        from ccert.schemas.lab_stream import LiveView

        path = f"/campaigns/{campaign_id}/live"
        deadline = None if timeout is None else time.monotonic() + timeout
        read = 30.0 if timeout is None else min(30.0, timeout)
        try:
            with self._http.stream(
                "GET",
                path,
                headers={"Accept": "text/event-stream"},
                timeout=httpx.Timeout(self._http.timeout.connect, read=read),
            ) as r:
                if r.status_code >= 400:
                    r.read()
                    try:
                        msg = str(r.json().get("error", r.text))
                    except ValueError:
                        msg = r.text
                    raise ApiError(r.status_code, _first_line(msg) or r.reason_phrase)
                data: list[str] = []
                for line in r.iter_lines():
                    if line.startswith("data:"):
                        data.append(line[5:].strip())
                    elif not line and data:
                        yield self._model(LiveView, json.loads("".join(data)), f"GET {path}")
                        data = []
                    if deadline is not None and time.monotonic() > deadline:
                        return
        except httpx.ReadTimeout:
            if deadline is not None and time.monotonic() >= deadline - 0.5:
                return
            raise Unreachable(f"GET {self.base_url}{path}: the event stream went silent") from None
        except httpx.TransportError as exc:
            why = _first_line(str(exc)) or type(exc).__name__
            raise Unreachable(f"cannot reach the coordinator at {self.base_url}: {why}") from None

    def upload(
        self, campaign_id: int, result: dict[str, Any], idempotency_key: str | None = None
    ) -> dict[str, Any]:
        headers = {} if idempotency_key is None else {"Idempotency-Key": idempotency_key}
        return dict(
            self._call("POST", f"/campaigns/{campaign_id}/tests", json=result, headers=headers)
        )

    # ------------------------------------------------------------------ raw test records

    def upload_record(
        self, campaign_id: int, upload: dict[str, Any], idempotency_key: str | None = None
    ) -> dict[str, Any]:
        """Upload a raw test record with its priors (a ``test-upload/1`` body, e.g. from
        :func:`ccert.schemas.record_upload.make_upload`).  The coordinator stores it and queues
        its estimate: ``{test_id, job_id, status: "estimating", sha256, duplicate}`` (a repeat
        returns the original test and job); follow it with :meth:`test` / :meth:`wait_test`."""
        if "record" not in upload:
            raise ValueError("upload_record needs a test-upload/1 body with a 'record'")
        return self.upload(campaign_id, upload, idempotency_key)

    def tests(self, campaign_id: int) -> dict[str, Any]:
        """The campaign's tests: status (estimating | done | failed), bounds when done."""
        return dict(self._call("GET", f"/campaigns/{campaign_id}/tests"))

    def test(self, campaign_id: int, test_id: str) -> dict[str, Any]:
        """One test: its estimate, bounds and kind, warnings, the estimate job."""
        from urllib.parse import quote

        return dict(
            self._call("GET", f"/campaigns/{campaign_id}/tests/{quote(str(test_id), safe='')}")
        )

    def wait_test(
        self, campaign_id: int, test_id: str, timeout: float = 300.0, poll: float = 0.2
    ) -> dict[str, Any]:
        """Poll until the test's estimate is done or failed."""
        deadline = time.monotonic() + timeout
        while True:
            t = self.test(campaign_id, test_id)
            if t["status"] != "estimating":
                return t
            if time.monotonic() > deadline:
                raise WaitTimeout(
                    f"test {test_id} of campaign {campaign_id} still estimating after {timeout:g} s"
                )
            time.sleep(poll)

    def decisions(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}/decisions"))

    def controllers(self, campaign_id: int, status: str | None = None) -> Decisions:
        """Status and evidence per controller; ``status`` certified | rejected | undecided."""
        return self._typed(Decisions, f"/campaigns/{campaign_id}/controllers", {"status": status})

    def cells(self, campaign_id: int) -> dict[str, Any]:
        """A done k-cell campaign's run: ``{campaign_id, names, alpha, box, cells, tests,
        log}``."""
        return dict(self._call("GET", f"/campaigns/{campaign_id}/cells"))

    def certificate(self, campaign_id: int) -> dict[str, Any]:
        return dict(self._call("GET", f"/campaigns/{campaign_id}/certificate"))

    def report_data(self, campaign_id: int, max_gap: int | None = None) -> ReportData:
        """Everything the campaign report draws (``report-data/1``, schemas/report.py)."""
        from ccert.schemas.report import ReportData

        return self._typed(
            ReportData, f"/campaigns/{campaign_id}/report-data", {"max_gap": max_gap}
        )

    # ------------------------------------------------------------------ jobs, workers

    def jobs(
        self,
        campaign: int | None = None,
        status: str | None = None,
        kind: str | None = None,
        limit: int | None = None,
    ) -> JobList:
        """Jobs newest first (the server's default limit 100, at most 1000)."""
        return self._typed(
            JobList, "/jobs", {"campaign": campaign, "status": status, "kind": kind, "limit": limit}
        )

    def workers(self) -> WorkerList:
        return self._typed(WorkerList, "/workers")

    # ------------------------------------------------------------------ accounts (admin)

    def create_token(
        self,
        role: str,
        label: str | None = None,
        *,
        project: str | None = None,
        expires_at: str | None = None,
        expires_in: str | None = None,
    ) -> TokenCreated:
        """A new token (``POST /tokens``); ``expires_at`` ISO 8601 with a time zone, or
        ``expires_in`` such as ``90d``."""
        body = {
            k: v
            for k, v in (
                ("role", role),
                ("label", label),
                ("project", project),
                ("expires_at", expires_at),
                ("expires_in", expires_in),
            )
            if v is not None
        }
        return self._model(TokenCreated, self._call("POST", "/tokens", json=body), "POST /tokens")

    def tokens(self) -> TokenList:
        """Every token, never its secret (``GET /tokens``)."""
        return self._typed(TokenList, "/tokens")

    def revoke_token(self, token_id: int) -> TokenInfo:
        """Revoke a token (``POST /tokens/{id}/revoke``; revoking again changes nothing)."""
        path = f"/tokens/{token_id}/revoke"
        return self._model(TokenInfo, self._call("POST", path), f"POST {path}")

    def create_project(self, name: str) -> ProjectInfo:
        return self._model(
            ProjectInfo, self._call("POST", "/projects", json={"name": name}), "POST /projects"
        )

    def projects(self) -> ProjectList:
        return self._typed(ProjectList, "/projects")


def upload_body(
    fact: Any, frf: Any | None = None, evidence: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The POST /campaigns/{id}/tests body for a test fact (engine ``TestFact``).

    ``frf`` is the plant response the test revealed at the fact's points (complex
    array, ranking only); ``evidence`` what the bounds were derived from.
    """

    def arr(x: Any) -> list[Any] | None:
        return None if x is None else x.tolist()

    body: dict[str, Any] = {
        "controller_id": None,
        "b_lower": fact.b_lower,
        "b_upper": fact.b_upper,
        "kind": fact.kind,
        "stable": fact.stable,
        "band_lower": arr(fact.band_lower),
        "points": arr(fact.points),
        "point_upper": arr(fact.point_upper),
        "evidence": evidence or {},
    }
    if frf is not None:
        body["plant_frf"] = {"re": frf.real.tolist(), "im": frf.imag.tolist()}
    return body
