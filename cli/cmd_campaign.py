"""``ccert campaign …``: a test team's client of a running coordinator, over HTTP.

    ccert campaign create FILE            a campaign/1 spec (JSON or YAML), or a
                                          kcell-campaign/1 file [--simulate-truth T]
                                          [--project NAME] (admin: the owning project)
    ccert campaign list
    ccert campaign status ID
    ccert campaign wait ID [--until ready|done] [--timeout S]
    ccert campaign next ID                the proposed next test
    ccert campaign watch ID [--stream S] [--once] [--until-finished] [--timeout S]
                                          the live tests labs stream (ccert lab run)
    ccert campaign upload ID RESULT.json [--idempotency-key K]
    ccert campaign upload-record ID RECORD.npz --priors PRIORS.json [--meta META.json] [--wait]
    ccert campaign tests ID [TEST_ID]     uploaded tests, their estimates and jobs
    ccert campaign controllers ID [--status certified|rejected|undecided]
    ccert campaign cells ID [--csv [FILE]]   a k-cell campaign's cells
    ccert campaign certificate ID [--out FILE]
    ccert campaign jobs [ID] [--status S] [--kind K] [--limit N]
    ccert campaign workers                the coordinator's workers and their jobs

Where the coordinator is: ``--url`` / ``--token``, else ``$CCERT_URL`` / ``$CCERT_TOKEN``,
else the JSON file ``{"url": …, "token": …}`` at ``$CCERT_CONFIG`` or
``~/.config/ccert/client.json`` (each of url and token is taken from the first place that
has it).  ``--json`` prints the server's JSON reply (a list comes as ``{"campaigns": […]}``
and so on); the default output is short.  Exit codes: 2 the request was refused (4xx) or
the input is bad, 5 the coordinator cannot be reached or failed, 6 a wait timed out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ccert.schemas.documents import SchemaError

OUTCOMES = ("certified", "rejected", "undecided")
JOB_STATUSES = ("queued", "running", "done", "failed")

if TYPE_CHECKING:
    from ccert.client import Client


def register(sub: Any) -> None:
    conn = argparse.ArgumentParser(add_help=False)
    conn.add_argument(
        "--url",
        help="coordinator URL, e.g. http://127.0.0.1:8000 (default: "
        "$CCERT_URL, else the config file)",
    )
    conn.add_argument(
        "--token",
        help="API token (default: $CCERT_TOKEN, else the config "
        "file; prefer those: a command-line token is visible to other users)",
    )
    conn.add_argument("--json", action="store_true", help="print the server's JSON reply")
    c = sub.add_parser(
        "campaign",
        help="create and follow campaigns on a coordinator (HTTP)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cs = c.add_subparsers(dest="campaign_command", required=True, metavar="COMMAND")

    def cmd(name: str, help_: str, func: Any, human: Any) -> argparse.ArgumentParser:
        p: argparse.ArgumentParser = cs.add_parser(name, help=help_, parents=[conn])
        p.set_defaults(func=func, human=human)
        return p

    p = cmd(
        "create", "create a campaign from a spec file (JSON or YAML)", cmd_create, print_created
    )
    p.add_argument(
        "file",
        help="campaign/1 spec: plant, controllers, alpha, strategy, …; or a kcell-campaign/1 "
        "file (a parameter box certified by k-cells on a simulated truth)",
    )
    p.add_argument(
        "--simulate-truth",
        metavar="P.json",
        help="kcell-campaign/1 files: the truth plant the coordinator runs the tests on "
        "exactly (stored as the document's simulated_truth)",
    )
    p.add_argument(
        "--project",
        metavar="NAME",
        help="admin token only: the project that owns it (default: 'default'; a team "
        "token's campaigns are its own project's)",
    )
    cmd("list", "list the campaigns", cmd_list, print_list)
    p = cmd("status", "a campaign's state and counts", cmd_status, print_status)
    p.add_argument("id", type=int)
    p = cmd(
        "wait",
        "wait until the precomputation is over (or every controller is decided)",
        cmd_wait,
        print_status,
    )
    p.add_argument("id", type=int)
    p.add_argument(
        "--until",
        choices=("ready", "done"),
        default="ready",
        help="ready: precomputed (default); done: every controller decided",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up after S seconds (exit 6; default 600)",
    )
    p = cmd("next", "the proposed next test", cmd_next, print_next)
    p.add_argument("id", type=int)
    p = cmd(
        "watch",
        "follow the campaign's live tests (streamed by ccert lab run) as they run",
        cmd_watch,
        print_watch,
    )
    p.add_argument("id", type=int)
    p.add_argument("--once", action="store_true", help="print the view now and exit")
    p.add_argument(
        "--stream", action="append", metavar="STREAM_ID", help="only these streams (repeatable)"
    )
    p.add_argument(
        "--until-finished",
        action="store_true",
        help="exit once every stream is finished (and there is at least one)",
    )
    p.add_argument(
        "--timeout", type=float, default=None, metavar="S", help="exit after S seconds (exit 6)"
    )
    p = cmd("upload", "upload a test result file (JSON or YAML)", cmd_upload, print_upload)
    p.add_argument("id", type=int)
    p.add_argument(
        "result",
        help="a raw test record with its priors (test-upload/1), or precomputed bounds "
        "(controller_id, b_lower, b_upper, kind, …: stored as kind 'asserted', and only by a "
        "campaign created with accept_asserted_bounds: true)",
    )
    p.add_argument(
        "--idempotency-key", metavar="K", help="resending with the same key records the result once"
    )
    p = cmd(
        "upload-record",
        "upload a raw test record with its priors (the coordinator estimates it)",
        cmd_upload_record,
        print_upload_record,
    )
    p.add_argument("id", type=int)
    p.add_argument(
        "record",
        help="NPZ test record (as `ccert simulate` writes it, metadata "
        "inside), or NPZ arrays injected, y, u with --meta",
    )
    p.add_argument("--meta", metavar="META.json", help="test-record/1 metadata (RecordMeta)")
    p.add_argument(
        "--priors",
        required=True,
        metavar="PRIORS.json",
        help='{"M", "rho" | "from_model_safety", "u_max", "u_bar", '
        '"noise_bound" | "noise_amplitude"} (missing ones: the campaign\'s)',
    )
    p.add_argument("--controller-id", default=None, help="default: the record's")
    p.add_argument(
        "--idempotency-key", metavar="K", help="resending with the same key stores the record once"
    )
    p.add_argument("--wait", action="store_true", help="wait for the estimate")
    p.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="with --wait: give up after S seconds (exit 6; default 600)",
    )
    p = cmd(
        "tests",
        "the campaign's tests (or one test): status, bounds, estimate job",
        cmd_tests,
        print_tests,
    )
    p.add_argument("id", type=int)
    p.add_argument("test_id", nargs="?", help="one test (e.g. T3:C7)")
    p = cmd("controllers", "status and evidence per controller", cmd_controllers, print_controllers)
    p.add_argument("id", type=int)
    p.add_argument("--status", choices=OUTCOMES, help="only controllers with this outcome")
    p.add_argument(
        "--csv",
        nargs="?",
        const="-",
        metavar="FILE",
        help="the decisions as CSV (controller, status, outcome, bound, tests, inequality), "
        "to FILE or stdout",
    )
    p = cmd("cells", "a done k-cell campaign's cells and tests", cmd_cells, print_cells)
    p.add_argument("id", type=int)
    p.add_argument(
        "--csv",
        nargs="?",
        const="-",
        metavar="FILE",
        help="the cells as CSV (one column per parameter, half_side, status, by_test, via), "
        "to FILE or stdout",
    )
    p = cmd(
        "certificate",
        "the campaign's certificate (check it with `ccert verify`)",
        cmd_certificate,
        print_certificate,
    )
    p.add_argument("id", type=int)
    p.add_argument("--out", metavar="FILE", help="write it to FILE (default: stdout)")
    p = cmd("jobs", "the coordinator's jobs, newest first", cmd_jobs, print_jobs)
    p.add_argument("id", type=int, nargs="?", help="only this campaign's jobs")
    p.add_argument("--status", choices=JOB_STATUSES)
    p.add_argument("--kind", help="e.g. campaign.precompute")
    p.add_argument(
        "--limit",
        type=int,
        default=None,
        metavar="N",
        help="at most N jobs (server default 100, at most 1000)",
    )
    cmd(
        "workers",
        "the coordinator's workers and the jobs they hold or did",
        cmd_workers,
        print_workers,
    )


# --------------------------------------------------------------------------- connection


def config_path() -> tuple[Path, bool]:
    """The client config file, and whether it was named explicitly ($CCERT_CONFIG)."""
    named = os.environ.get("CCERT_CONFIG")
    if named:
        return Path(named).expanduser(), True
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "ccert" / "client.json", False


def read_config(path: Path, required: bool) -> dict[str, Any]:
    if not path.exists() and not required:
        return {}
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise SchemaError(f"{path}: cannot read the client config: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise SchemaError(f"{path}: invalid JSON at line {exc.lineno}: {exc.msg}") from None
    if not isinstance(data, dict):
        raise SchemaError(
            f'{path}: the client config must be a JSON object {{"url": …, "token": …}}'
        )
    for k in ("url", "token"):
        if k in data and not isinstance(data[k], str):
            raise SchemaError(f"{path}: {k}: must be a string")
    return data


def connection(args: argparse.Namespace) -> tuple[str, str]:
    """URL and token: the flags, else the environment, else the config file."""
    url = args.url or os.environ.get("CCERT_URL") or None
    token = args.token or os.environ.get("CCERT_TOKEN") or None
    path, named = config_path()
    if url is None or token is None:
        cfg = read_config(path, named)
        url = url or cfg.get("url") or None
        token = token or cfg.get("token") or None
    where = f'write {{"url": …, "token": …}} to {path}'
    if url is None:
        raise SchemaError(f"no coordinator URL: give --url, set CCERT_URL or {where}")
    if token is None:
        raise SchemaError(
            f"no API token: give --token, set CCERT_TOKEN or {where} "
            "(`ccert token create --role team` makes one)"
        )
    if not url.startswith(("http://", "https://")):
        raise SchemaError(f"coordinator URL {url!r}: must start with http:// or https://")
    return url, token


def _client(args: argparse.Namespace) -> Client:
    from ccert.client import Client

    url, token = connection(args)
    return Client(url, token)


def _document(path: str, what: str) -> dict[str, Any]:
    from ccert.schemas.documents import find_nonfinite, read_document

    data = read_document(path)
    if not isinstance(data, dict):
        raise SchemaError(f"{path}: {what} must be a JSON object")
    found = find_nonfinite(data)  # YAML may hold .nan / .inf, which the API cannot carry
    if found is not None:
        raise SchemaError(f"{path}: {found[0]}: non-finite number {found[1]} is not allowed")
    return data


# --------------------------------------------------------------------------- commands


def cmd_create(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.schemas.documents import parse_campaign
    from ccert.schemas.kcell import is_kcell_document, parse_kcell_campaign

    data = _document(args.file, "a campaign")
    # refuse a bad file here, naming it, before any call
    if is_kcell_document(data):
        if args.simulate_truth is not None:
            from ccert.schemas.documents import load_system
            from ccert.schemas.lti import from_state_space

            truth = load_system(args.simulate_truth)
            data["simulated_truth"] = from_state_space(truth).model_dump(mode="json")
        kc = parse_kcell_campaign(data, args.file)
        if kc.simulated_truth is None:
            raise SchemaError(
                f"{args.file}: a k-cell campaign runs its tests on a simulated truth: give "
                "--simulate-truth P.json (or simulated_truth in the file)"
            )
    else:
        if args.simulate_truth is not None:
            raise SchemaError(
                "--simulate-truth: only for kcell-campaign/1 files (a campaign/1's tests "
                "come from the lab: `ccert campaign upload-record`)"
            )
        parse_campaign(data, args.file)
    with _client(args) as c:
        return dict(c.create(data, project=args.project).model_dump(mode="json"))


def cmd_list(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        return {"campaigns": c.campaigns()}


def cmd_status(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        return c.status(args.id)


def cmd_wait(args: argparse.Namespace) -> dict[str, Any]:
    if not args.timeout > 0:
        raise SchemaError(f"--timeout: {args.timeout:g} must be > 0")
    with _client(args) as c:
        if args.until == "done":
            return c.wait_done(args.id, timeout=args.timeout)
        return c.wait_ready(args.id, timeout=args.timeout)


def cmd_next(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        return c.next(args.id)


def cmd_watch(args: argparse.Namespace) -> dict[str, Any]:
    """Print a line per stream at every change (not with --json); return the last view."""
    from ccert.client import WaitTimeout
    from ccert.live_view import stream_lines
    from ccert.schemas.lab_stream import LiveView

    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise SchemaError("--timeout: must be a positive number of seconds")
    with _client(args) as c:
        wanted = set(args.stream or ())

        def only(view: LiveView) -> LiveView:
            if not wanted:
                return view
            keep = [x for x in view.streams if x.stream_id in wanted]
            return view.model_copy(update={"streams": keep})

        if args.once:
            view = only(c.live(args.id))
            return {"once": True, "events": 1, "view": view.model_dump(mode="json")}
        events, last, done = 0, None, False
        for full in c.live_events(args.id, timeout=args.timeout):
            view = only(full)
            events, last = events + 1, view
            if not args.json:
                for line in stream_lines(view):
                    print(line, flush=True)
            done = bool(view.streams) and all(x.state == "finished" for x in view.streams)
            if args.until_finished and done:
                break
        if args.until_finished and not done:
            raise WaitTimeout(
                f"campaign {args.id}: live tests still running after {args.timeout:g} s"
                if args.timeout is not None
                else f"campaign {args.id}: the event stream ended before the tests finished"
            )
        return {
            "once": False,
            "events": events,
            "view": None if last is None else last.model_dump(mode="json"),
        }


def print_watch(out: dict[str, Any]) -> None:
    from ccert.live_view import stream_lines
    from ccert.schemas.lab_stream import LiveView

    if out["once"] and out["view"] is not None:  # (streamed lines were printed as they came)
        for line in stream_lines(LiveView.model_validate(out["view"])):
            print(line)


def cmd_upload(args: argparse.Namespace) -> dict[str, Any]:
    body = _document(args.result, "a test result")
    with _client(args) as c:
        return c.upload(args.id, body, idempotency_key=args.idempotency_key)


def _record_upload(args: argparse.Namespace) -> dict[str, Any]:
    """The test-upload/1 body of a record file and a priors file (validated here)."""
    import numpy as np
    from pydantic import ValidationError

    from ccert.schemas.documents import format_validation_error
    from ccert.schemas.record_io import load_record, make_record
    from ccert.schemas.record_meta import RecordMeta
    from ccert.schemas.record_upload import UploadPriors, make_upload

    try:
        priors = UploadPriors.model_validate(_document(args.priors, "priors"))
    except ValidationError as err:
        raise SchemaError(format_validation_error(err, args.priors)) from None
    if args.meta is None:
        rec = load_record(args.record)
    else:
        try:
            meta = RecordMeta.model_validate(_document(args.meta, "record metadata"))
        except ValidationError as err:
            raise SchemaError(format_validation_error(err, args.meta)) from None
        try:
            with np.load(args.record, allow_pickle=False) as z:
                missing = [k for k in ("injected", "y", "u") if k not in z.files]
                if missing:
                    raise SchemaError(f"{args.record}: missing array(s) {', '.join(missing)}")
                arrs = {k: np.asarray(z[k], dtype=float) for k in ("injected", "y", "u")}
        except (OSError, ValueError) as exc:
            if isinstance(exc, SchemaError):
                raise
            raise SchemaError(f"{args.record}: cannot read NPZ arrays: {exc}") from None
        try:
            rec = make_record(meta, arrs["injected"], arrs["y"], arrs["u"])
        except SchemaError as exc:
            raise SchemaError(f"{args.record}: {exc}") from None
    return make_upload(
        rec.meta, rec.injected, rec.y, rec.u, priors, controller_id=args.controller_id
    )


def cmd_upload_record(args: argparse.Namespace) -> dict[str, Any]:
    if args.wait and not args.timeout > 0:
        raise SchemaError(f"--timeout: {args.timeout:g} must be > 0")
    body = _record_upload(args)
    with _client(args) as c:
        out = c.upload_record(args.id, body, idempotency_key=args.idempotency_key)
        if args.wait:
            out["test"] = c.wait_test(args.id, out["test_id"], timeout=args.timeout)
    return out


def cmd_tests(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        if args.test_id is not None:
            return c.test(args.id, args.test_id)
        return c.tests(args.id)


def cmd_controllers(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        out = dict(c.controllers(args.id, args.status).model_dump(mode="json"))
    if args.csv:
        from ccert.tables import csv_out, csv_text

        cols = ["controller", "status", "outcome", "bound", "bound_label", "tests", "inequality"]
        csv_out(out, args.csv, csv_text(cols, ([c[k] for k in cols] for c in out["controllers"])))
    return out


def cmd_cells(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        out = c.cells(args.id)
    if args.csv:
        from ccert.tables import csv_out, csv_text

        header = [*out["names"], "half_side", "status", "by_test", "via"]
        rows = (
            [*x["center"], x["half"], x["status"], x["by_test"], x["via"]] for x in out["cells"]
        )
        csv_out(out, args.csv, csv_text(header, rows))
    return out


def cmd_certificate(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        doc = c.certificate(args.id)
    if args.out is None:
        args.human = print_document  # the document itself, to stdout
        return doc
    try:
        Path(args.out).write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    except OSError as exc:
        raise SchemaError(f"{args.out}: cannot write the certificate: {exc.strerror}") from None
    return {
        "campaign": args.id,
        "certificate": str(Path(args.out).resolve()),
        "summary": doc.get("summary"),
    }


def cmd_jobs(args: argparse.Namespace) -> dict[str, Any]:
    if args.limit is not None and not 1 <= args.limit <= 1000:
        raise SchemaError(f"--limit: {args.limit} must be between 1 and 1000")
    with _client(args) as c:
        return dict(c.jobs(args.id, args.status, args.kind, args.limit).model_dump(mode="json"))


def cmd_workers(args: argparse.Namespace) -> dict[str, Any]:
    with _client(args) as c:
        return dict(c.workers().model_dump(mode="json"))


# --------------------------------------------------------------------------- human output


def _f(x: Any, digits: int = 4) -> str:
    return "–" if x is None else f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def print_created(out: dict[str, Any]) -> None:
    project = f" in project {out['project']!r}" if out.get("project") else ""
    print(
        f"campaign {out['id']} created{project}: {out['name']!r}, {out['controllers']} "
        f"controllers, {out['status']} (`ccert campaign wait {out['id']}`)"
    )


def print_cells(out: dict[str, Any]) -> None:
    box = 1.0
    for lo, hi in out["box"]:
        box *= hi - lo
    k = len(out["names"])
    area: dict[str, float] = {}
    count: dict[str, int] = {}
    for c in out["cells"]:
        area[c["status"]] = area.get(c["status"], 0.0) + (2 * c["half"]) ** k
        count[c["status"]] = count.get(c["status"], 0) + 1
    print(
        f"campaign {out['campaign_id']}: {len(out['tests'])} tests, {len(out['cells'])} cells; "
        f"{100 * area.get('certified', 0.0) / box:.1f}% of the box certified"
    )
    for status in sorted(count):
        print(f"  {status}: {count[status]} cells, {100 * area[status] / box:.1f}% of the box")


def print_list(out: dict[str, Any]) -> None:
    rows = out["campaigns"]
    if not rows:
        print("no campaigns")
        return
    print(f"{'id':>5}  {'status':<12} {'alpha':>6}  {'strategy':<8}  name")
    for c in rows:
        print(
            f"{c['id']:>5}  {c['status']:<12} {_f(c.get('alpha')):>6}  "
            f"{c.get('strategy') or '–':<8}  {c['name']}"
        )


def print_status(out: dict[str, Any]) -> None:
    n = out["counts"]
    print(f"campaign {out['id']} {out['name']!r}: {out['status']}")
    print(
        f"  α = {_f(out.get('alpha'))}, strategy {out.get('strategy')}; certify level "
        f"{_f(out.get('certify_level'))}, reject level {_f(out.get('reject_level'))}"
    )
    if not out.get("kcell"):  # a k-cell campaign has cells, printed below
        print(
            f"  {n['controllers']} controllers, {n['tests']} tests: {n['certified']} certified, "
            f"{n['rejected']} rejected, {n['undecided']} undecided"
        )
    if out.get("accept_asserted_bounds"):
        print("  accepts asserted bounds (precomputed, without a record): labelled 'asserted'")
    jobs = out.get("jobs") or {}
    print("  jobs: " + (", ".join(f"{v} {k}" for k, v in sorted(jobs.items())) or "none"))
    pre = out.get("precompute")
    if pre:
        err = f" — {pre['error']}" if pre.get("error") else ""
        what = "k-cell run" if out.get("kcell") else "precompute"
        print(f"  {what}: {pre['status']} (attempts {pre['attempts']}){err}")
    kc = out.get("kcell")
    if kc:
        print(
            f"  k-cells ({kc['cover']} cover) on the box {kc['box']} of "
            f"{', '.join(kc['parameters'])}, at most {kc['max_tests']} tests"
        )
        if kc.get("certified_fraction") is not None:
            print(
                f"  {kc['tests']} tests: {100 * kc['certified_fraction']:.1f}% of the box "
                f"certified (`ccert campaign cells {out['id']}`)"
            )


def print_next(out: dict[str, Any]) -> None:
    if out["done"]:
        print(f"done: {out['reason']}")
        return
    print(
        f"next test: {out['controller']} — {out['reason']} (score {_f(out.get('score'))}, "
        f"predicted b {_f(out.get('predicted_b'))})"
    )
    td = out.get("test_design")
    if td and td.get("available"):
        print(
            f"  test length: N = {td['n_period']}, N_r = {td['n_pre']}, K = {td['periods']} "
            f"({td['samples']} samples): predicted b⁻ {_f(td['predicted_b_lower'])} "
            f"({td['target']}{'' if td['reached'] else ', not reached'}; "
            f"{'enough' if td['certifies_at_level'] else 'not enough'} to certify it at the "
            f"campaign's level)"
        )
    elif td:
        print(f"  test length: {td['reason']}")


def print_upload(out: dict[str, Any]) -> None:
    what = "already recorded as" if out.get("duplicate") else "recorded"
    if out.get("job_id") is not None:  # a raw record: its estimate is a queued job
        print(f"{what} {out.get('test_id')}: {out.get('status')}, estimate job {out['job_id']}")
    else:
        print(f"{what} {out.get('test_id')} (test record {out.get('test_record_id')})")
    d = out.get("decisions")
    if d:
        print(f"  certified {d['certified']}, rejected {d['rejected']}, undecided {d['undecided']}")
    for w in out.get("warnings") or []:
        print(f"  warning: {w}")
    nxt = out.get("next")
    if nxt:
        print("  next: " + ("done" if nxt["done"] else str(nxt["controller"])))


def _bounds(t: dict[str, Any]) -> str:
    if t.get("b_lower") is None:
        return str(t["status"])
    from ccert.schemas.bound_kind import kind_label

    who = f", by {t['asserted_by']}" if t.get("asserted_by") else ""
    return f"b ∈ [{t['b_lower']:.4g}, {t['b_upper']:.4g}] ({kind_label(t.get('kind'))}{who})"


def print_upload_record(out: dict[str, Any]) -> None:
    what = "already uploaded as" if out.get("duplicate") else "stored as"
    print(
        f"record {what} {out['test_id']} (sha256 {out['sha256'][:12]}…), estimate job "
        f"{out['job_id']}: {out['status']}"
    )
    t = out.get("test")
    if t:
        print(
            f"  {t['test_id']}: {_bounds(t)}"
            + ("" if t.get("stable") is not False else ", not known stable")
        )
        for w in t.get("warnings") or []:
            print(f"  WARNING: {w}")
        if t.get("error"):
            print(f"  estimate failed: {t['error']}")


def print_tests(out: dict[str, Any]) -> None:
    if "tests" not in out:  # one test
        print(f"{out['test_id']} ({out['controller']}, {out['source']}): {_bounds(out)}")
        job = out.get("job")
        if job:
            print(
                f"  estimate job {job['id']}: {job['status']} (attempts {job['attempts']}/"
                f"{job['max_attempts']}, worker {job['worker'] or '–'})"
            )
        for w in out.get("warnings") or []:
            print(f"  WARNING: {w}")
        if out.get("reason"):
            print(f"  trivial bounds: {out['reason']}")
        if out.get("error"):
            print(f"  error: {out['error']}")
        return
    n = out["counts"]
    print(
        f"campaign {out['campaign']}: {n['done']} done, {n['estimating']} estimating, "
        f"{n['failed']} failed"
    )
    for t in out["tests"]:
        print(f"  {t['test_id']:<28} {t['controller']:<20} {t['source']:<7} {_bounds(t)}")


def print_controllers(out: dict[str, Any]) -> None:
    n = out["counts"]
    print(
        f"campaign {out['campaign']}: {n['certified']} certified, {n['rejected']} rejected, "
        f"{n['undecided']} undecided"
    )
    from ccert.schemas.bound_kind import kind_label

    asserted = 0
    for c in out["controllers"]:
        st = c["outcome"] or c["status"]
        tests = ", ".join(c["tests"] or []) or "–"
        bound = kind_label(c["bound"]) if c["bound"] else "–"
        asserted += c["bound"] == "asserted"
        print(f"  {c['controller']:<24} {st:<10} {bound:<24} {tests}")
    if asserted:
        print(
            f"  {asserted} decision(s) rest on ASSERTED bounds (uploaded without a raw record): "
            "the uploader's word, not derived from test data; no certificate covers them"
        )


def print_certificate(out: dict[str, Any]) -> None:
    s = out.get("summary") or {}
    brief = ", ".join(f"{k} {v}" for k, v in s.items() if isinstance(v, int | float))
    print(
        f"certificate of campaign {out['campaign']} written to {out['certificate']}"
        + (f" ({brief})" if brief else "")
    )


def print_document(out: dict[str, Any]) -> None:
    print(json.dumps(out, indent=1, ensure_ascii=False))


def print_jobs(out: dict[str, Any]) -> None:
    n = out["counts"]
    print(", ".join(f"{v} {k}" for k, v in n.items()))
    for j in out["jobs"]:
        owner = j["lease_owner"] or "–"
        camp = "–" if j["campaign_id"] is None else j["campaign_id"]
        err = f"  {j['last_error']}" if j["last_error"] else ""
        lost = f", {j['lease_losses']} leases lost" if j.get("lease_losses") else ""
        print(
            f"  {j['id']:>6} {j['kind']:<24} {j['status']:<8} {j['attempts']}/"
            f"{j['max_attempts']}{lost}  campaign {camp}  {owner}{err}"
        )


def print_workers(out: dict[str, Any]) -> None:
    if not out["workers"]:
        print("no workers (none registered, and no job was leased yet)")
        return
    for w in out["workers"]:
        run = ", ".join(str(i) for i in w["running_jobs"]) or "none"
        host = f" on {w['host']}" if w["host"] else ""
        print(
            f"  {w['id']:<20} {w['status']:<12}{host}  running: {run}; done: "
            f"{w['jobs_done']}; last seen {w['last_seen_at'] or '–'}"
        )
