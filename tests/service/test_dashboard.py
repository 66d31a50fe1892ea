"""The web dashboard (issue 7 item 3) against a real uvicorn server on port 0.

The static files are checked over HTTP; then, when Chromium is installed
(``/usr/bin/chromium``, Debian package), a headless Chromium driven over the DevTools
protocol (a minimal WebSocket client below, no extra dependency) loads the page, enters the
token, opens Park's SISO campaign, sees the certification map and the proposed next test,
uploads asserted bounds through the form on a campaign that accepts them (and sees a
refused one's error, and the decisions labelled asserted) and saves a screenshot ``dashboard.png`` in the test's temporary directory.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import pytest

from ccert.service.api import create_app
from ccert.service.api.dashboard import mount_dashboard
from ccert.service.api.server import ThreadedServer
from ccert.service.settings import Settings
from tests.helpers import ADMIN, API, Live, migrated_url, park_spec, wait_ready

CHROMIUM = os.environ.get("CCERT_CHROMIUM", "/usr/bin/chromium")


# --------------------------------------------------------------------------- server


def start_dashboard_server(settings: Settings, timeout: float = 30.0) -> Live:
    app = create_app(settings)
    mount_dashboard(app)
    mount_dashboard(app)  # idempotent: create_app already mounts it
    srv = ThreadedServer(app)
    srv.start(timeout)
    return Live(srv.url, settings.url, srv.server, srv.thread, app)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    url = migrated_url("sqlite", tmp_path_factory.mktemp("dash"), None)
    srv = start_dashboard_server(
        Settings(database_url=url, admin_token=ADMIN, max_body_bytes=1024 * 1024)
    )
    assert srv.server.started, "server did not start"
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def team_token(live: Live) -> str:
    with live.client(ADMIN) as c:
        r = c.post("/tokens", json={"role": "team", "label": "dashboard-test"})
        assert r.status_code == 201, r.text
        return str(r.json()["token"])


@pytest.fixture(scope="module")
def campaign(live: Live, team_token: str) -> dict[str, Any]:
    """Park's campaign, accepting asserted bounds: the page's form posts bounds without a
    record, which a default campaign refuses (the form is hidden there)."""
    with live.client(team_token) as c:
        r = c.post("/campaigns", json={**park_spec(), "accept_asserted_bounds": True})
        assert r.status_code == 201, r.text
        st = wait_ready(c, r.json()["id"])
        assert st["status"] == "ready", st
        return st


# --------------------------------------------------------------------------- static files


def test_index_served_without_auth(live: Live) -> None:
    r = httpx.get(live.base + "/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert "<title>ccert dashboard</title>" in r.text
    assert '<script src="/dashboard/dashboard.js">' in r.text
    assert "default-src 'self'" in r.headers["content-security-policy"]
    # nothing is loaded from another origin (the network is closed)
    assert "http://" not in r.text and "https://" not in r.text


def test_assets_served(live: Live) -> None:
    js = httpx.get(live.base + "/dashboard/dashboard.js")
    assert js.status_code == 200
    assert js.headers["content-type"].startswith("text/javascript")
    assert "sessionStorage" in js.text and "/api/v1" in js.text
    css = httpx.get(live.base + "/dashboard/dashboard.css")
    assert css.status_code == 200 and css.headers["content-type"].startswith("text/css")
    assert httpx.get(live.base + "/dashboard/").status_code == 200
    for bad in ("/dashboard/nope.js", "/dashboard/..%2Fdashboard.py"):
        r = httpx.get(live.base + bad)
        assert r.status_code == 404 and "error" in r.json()


def test_api_still_needs_token(live: Live) -> None:
    assert httpx.get(live.base + API + "/campaigns").status_code == 401
    assert httpx.get(live.base + "/healthz").status_code == 200


# --------------------------------------------------------------------------- live events


def _watch(base: str, cid: int, token: str) -> socket.socket:
    """A raw Server-Sent Events watcher of ``/campaigns/{cid}/live``, its first event read."""
    u = urlparse(base)
    # 5 s: with a thread per waiting watcher, the 41st would wait 15 s for one
    sock = socket.create_connection((u.hostname, u.port), timeout=5)
    sock.sendall(
        f"GET {API}/campaigns/{cid}/live HTTP/1.1\r\nHost: {u.netloc}\r\n"
        f"Authorization: Bearer {token}\r\nAccept: text/event-stream\r\n\r\n".encode()
    )
    got = b""
    while b"event: live" not in got:
        chunk = sock.recv(65536)
        assert chunk, got
        got += chunk
    assert got.startswith(b"HTTP/1.1 200"), got[:200]
    return sock


def test_live_watchers_hold_no_thread_and_do_not_keep_the_server_from_stopping(
    tmp_path: Path,
) -> None:
    """More open live views than the server's thread pool (40) leave the API answering, and
    the server stops with watchers still connected (within its graceful-shutdown limit):
    the events poll the view's version on the event loop instead of a thread waiting."""
    url = migrated_url("sqlite", tmp_path, None)
    app = create_app(Settings(database_url=url, admin_token=ADMIN))
    srv = ThreadedServer(app, graceful_seconds=1)
    assert srv.start(30)
    watchers: list[socket.socket] = []
    try:
        with httpx.Client(
            base_url=srv.url + API, headers={"Authorization": f"Bearer {ADMIN}"}, timeout=60
        ) as c:
            token = c.post("/tokens", json={"role": "team", "label": "w"}).json()["token"]
            spec = park_spec()
            spec["controllers"] = spec["controllers"][:3]
            r = c.post("/campaigns", json=spec, headers={"Authorization": f"Bearer {token}"})
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            c.headers["Authorization"] = f"Bearer {token}"
            assert wait_ready(c, cid)["status"] == "ready"
            watchers = [_watch(srv.url, cid, token) for _ in range(48)]
            assert c.get(f"/campaigns/{cid}", timeout=5).status_code == 200
        srv.stop()
        assert not srv.thread.is_alive()
    finally:
        for w in watchers:
            w.close()
        srv.stop()


# --------------------------------------------------------------------------- browser


class WebSocket:
    """Just enough of RFC 6455 for the DevTools protocol: text frames, client-masked."""

    def __init__(self, url: str, timeout: float = 30.0) -> None:
        u = urlparse(url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {u.path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\n"
                "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError("websocket handshake: connection closed")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"websocket handshake refused: {head[:200]!r}")

    def _exact(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("websocket closed")
            buf += chunk
        return bytes(buf)

    def send(self, text: str) -> None:
        data = text.encode()
        n = len(data)
        head = bytes([0x81])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack("!Q", n)
        mask = os.urandom(4)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def recv(self) -> str:
        parts = bytearray()
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._exact(8))[0]
            payload = self._exact(n)  # the server does not mask
            op = b0 & 0x0F
            if op == 0x8:
                raise ConnectionError("websocket closed by the browser")
            if op in (0x9, 0xA):  # ping/pong: ignore
                continue
            parts += payload
            if b0 & 0x80:
                return parts.decode()

    def close(self) -> None:
        self.sock.close()


class Browser:
    """A headless Chromium and one page, driven over the DevTools protocol."""

    def __init__(self, profile: Path) -> None:
        self.proc = subprocess.Popen(
            [
                CHROMIUM,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--disable-dev-shm-usage",
                f"--user-data-dir={profile}",
                "--remote-debugging-port=0",
                "--window-size=1200,1800",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.05)
        port = int(port_file.read_text().split("\n")[0])
        pages = [
            t for t in httpx.get(f"http://127.0.0.1:{port}/json/list").json() if t["type"] == "page"
        ]
        self.ws = WebSocket(pages[0]["webSocketDebuggerUrl"])
        self.seq = 0
        self.console: list[str] = []
        self.call("Runtime.enable")
        self.call("Page.enable")
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=1200,
            height=1800,
            deviceScaleFactor=1,
            mobile=False,
        )

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.seq += 1
        me = self.seq
        self.ws.send(json.dumps({"id": me, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("method") == "Runtime.exceptionThrown":
                self.console.append(json.dumps(msg["params"]["exceptionDetails"])[:500])
            if msg.get("method") == "Runtime.consoleAPICalled":
                self.console.append(
                    " ".join(
                        str(a.get("value", a.get("description"))) for a in msg["params"]["args"]
                    )
                )
            if msg.get("id") == me:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]  # type: ignore[no-any-return]

    def js(self, expr: str) -> Any:
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait(self, expr: str, what: str, timeout: float = 30.0) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            v = self.js(f"!!({expr})")  # a DOM node does not come back by value
            if v:
                return v
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}; console: {self.console}")
            time.sleep(0.1)

    def screenshot(self, path: Path) -> None:
        r = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
        path.write_bytes(base64.b64decode(r["data"]))

    def close(self) -> None:
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Browser]:
    if not (os.path.exists(CHROMIUM) or shutil.which(CHROMIUM)):
        pytest.skip(
            f"no Chromium at {CHROMIUM} (Debian package 'chromium'); the browser test needs it"
        )
    b = Browser(tmp_path / "chromium-profile")
    try:
        yield b
    finally:
        b.close()


def q(sel: str) -> str:
    return json.dumps(sel)


def test_dashboard_in_chromium(
    live: Live, team_token: str, campaign: dict[str, Any], browser: Browser, tmp_path: Path
) -> None:
    cid, n = campaign["id"], len(campaign["controller_ids"])
    b = browser
    text: Callable[[str], str] = lambda sel: b.js(  # noqa: E731
        f"(document.querySelector({q(sel)}) || {{}}).textContent || ''"
    )
    b.call("Page.navigate", url=live.base + "/")
    b.wait(
        "document.readyState === 'complete' && !document.getElementById('login').hidden",
        "the token form",
    )
    assert b.js("document.getElementById('app').hidden") is True

    # a wrong token is refused on the page
    b.js(
        "document.getElementById('token').value = 'wrong';"
        "document.querySelector('#login-form button').click()"
    )
    b.wait(
        "document.getElementById('login-error').textContent.includes('refused')",
        "the refused-token message",
    )

    # the right one: the campaign list renders
    b.js(
        f"document.getElementById('token').value = {json.dumps(team_token)};"
        "document.querySelector('#login-form button').click()"
    )
    b.wait(f"document.querySelector('#campaigns tr[data-id=\"{cid}\"]')", "the campaign row")
    assert b.js(f"sessionStorage.getItem('ccert.token') === {json.dumps(team_token)}")
    assert campaign["name"] in text("#campaigns tbody")

    # open the campaign: status, counts, the map with every controller, the next test
    b.js(f"document.querySelector('#campaigns tr[data-id=\"{cid}\"]').click()")
    b.wait(
        "document.querySelector('#map-svg') && document.querySelector('#next-controller')",
        "the map and the next test",
    )
    assert text("#c-status") == "ready"
    assert text("#count-controllers b") == str(n)
    assert b.js("document.querySelectorAll('#map-svg [data-controller]').length") == n
    nxt = httpx.get(
        live.base + API + f"/campaigns/{cid}/next",
        headers={"Authorization": f"Bearer {team_token}"},
    ).json()
    assert text("#next-controller") == nxt["controller"]
    assert text("#next-reason") == nxt["reason"]
    assert b.js("!!document.querySelector('#map-next')")
    assert "precompute" in text("#jobs")

    # a refused upload shows the API's error message
    bad = {
        "controller_id": nxt["controller"],
        "b_lower": 0.5,
        "b_upper": 0.1,
        "kind": "deterministic",
        "stable": True,
    }
    b.js(
        f"document.getElementById('upload-body').value = {json.dumps(json.dumps(bad))};"
        "document.getElementById('upload-submit').click()"
    )
    b.wait(
        "document.getElementById('upload-status').textContent.includes('refused')", "the refusal"
    )
    assert "422" in text("#upload-status") and "b_lower" in text("#upload-status")

    # an accepted upload (the form's template for the proposed test) is recorded
    b.js("document.getElementById('upload-template').click()")
    assert (
        json.loads(b.js("document.getElementById('upload-body').value"))["controller_id"]
        == nxt["controller"]
    )
    b.js("document.getElementById('upload-submit').click()")
    b.wait(
        "document.getElementById('upload-status').textContent.startsWith('recorded')",
        "the upload reply",
    )
    assert f"T1:{nxt['controller']}" in text("#upload-status")
    assert json.loads(text("#upload-reply"))["test_id"] == f"T1:{nxt['controller']}"
    # the polling refresh shows the new test in the counts and on the map
    b.wait("document.querySelector('#count-tests b').textContent === '1'", "tests = 1")
    b.wait(
        f"document.querySelector('#map-svg [data-controller={q(nxt['controller'])}]')"
        ".classList.contains('tested')",
        "the tested marker",
    )
    with live.client(team_token) as c:
        assert c.get(f"/campaigns/{cid}").json()["counts"]["tests"] == 1
    b.wait(
        "document.getElementById('refreshed').textContent.includes('polling')", "the polling note"
    )

    # a tight high bound for the new proposal certifies it and its ν-gap neighbours
    nxt2 = httpx.get(
        live.base + API + f"/campaigns/{cid}/next",
        headers={"Authorization": f"Bearer {team_token}"},
    ).json()
    good = {
        "controller_id": nxt2["controller"],
        "b_lower": 0.88,
        "b_upper": 0.89,
        "kind": "deterministic",
        "stable": True,
    }
    b.js(
        f"document.getElementById('upload-body').value = {json.dumps(json.dumps(good))};"
        "document.getElementById('upload-submit').click()"
    )
    b.wait(
        "document.getElementById('upload-status').textContent.includes('T2:')",
        "the second upload reply",
    )
    b.wait("document.querySelector('#count-tests b').textContent === '2'", "tests = 2")
    with live.client(team_token) as c:
        counts = c.get(f"/campaigns/{cid}").json()["counts"]
    assert counts["certified"] > 0, counts
    b.wait(
        f"document.querySelector('#count-certified b').textContent === '{counts['certified']}'",
        "the certified count",
    )
    # T2's controller, and T1's (seen tested on the page, then certified by T2's ν-gap ball)
    tc = b.js(
        "Array.from(document.querySelectorAll('#map-svg .mk.tested-certified'))"
        ".map((g) => g.dataset.controller).sort()"
    )
    assert tc == sorted({nxt["controller"], nxt2["controller"]}), tc
    assert (
        b.js(
            "document.querySelectorAll('#map-svg .mk.tested-certified, "
            "#map-svg .mk.certified').length"
        )
        == counts["certified"]
    )

    # what the form posted is labelled asserted: the warning, and every decision's kind
    b.wait("!document.getElementById('decisions-asserted').hidden", "the asserted warning")
    assert "ASSERTED" in text("#decisions-asserted")
    assert b.js("document.querySelectorAll('#decisions td.kind-asserted').length") == (
        counts["certified"] + counts["rejected"]
    )
    assert "asserted" in text("#upload-note") and not b.js(
        "document.getElementById('upload-form').hidden"
    )

    shot = tmp_path / "dashboard.png"
    b.screenshot(shot)
    assert shot.stat().st_size > 10_000
    assert not [m for m in b.console if "Error" in m], b.console
