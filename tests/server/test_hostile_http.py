"""Hostile HTTP: what a page on another site, a guesser of tokens or a reader of the logs can get (nothing).

Against the real app (TestClient over create_app on a SQLite file), a real `vmc serve` where its logs, raw request
lines and restarts matter, and a real viser app over its websocket. Extend it with every new header or cookie case.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgspec
import pytest
import viser
import websockets.sync.client
import websockets.sync.connection
from fastapi.testclient import TestClient
from websockets.exceptions import InvalidStatus

from server.api.app import create_app
from server.api.auth import COOKIE_NAME, FailureLimiter
from server.db.engine import Database
from server.settings import Settings
from server.viser_app.app import ViserApp
from tests.server.test_serve import free_port
from tests.server.test_viser_explorer import SocketClient
from tests.waiting import wait_for

TOKEN = "hostile-probe-token"


def secured(settings: Settings, **update: object) -> Settings:
    return settings.model_copy(update={"api_token": TOKEN, **update})


def open_session(c: TestClient, **headers: str) -> httpx.Response:
    """What a browser does first: open the page with the token in the address."""
    return c.get(f"/?token={TOKEN}", headers=headers, follow_redirects=False)


# --- the Host allow-list (DNS rebinding) ---------------------------------------------------------------------


def test_a_host_the_server_does_not_answer_to_gets_400(client: TestClient) -> None:
    """A page on evil.example whose DNS name was re-pointed at 127.0.0.1 reaches the server with its own Host."""
    for host in ("evil.example", "evil.example:8000", "127.0.0.1.evil.example", "", "a b"):
        for method, path in (("GET", "/api/v1/tasks"), ("GET", "/"), ("POST", "/api/v1/jobs")):
            response = client.request(method, path, headers={"Host": host}, json={"kind": "count"})
            assert response.status_code == 400, (host, method, path)
    assert "VMC_ALLOWED_HOSTS" in client.get("/", headers={"Host": "evil.example"}).json()["detail"]
    assert client.get("/api/v1/jobs").json()["count"] == 0
    for host in ("localhost:8000", "127.0.0.1", "127.0.0.1:8000", "[::1]:8000", "LOCALHOST."):
        assert client.get("/api/v1/tasks", headers={"Host": host}).status_code == 200, host


def test_with_a_token_the_allowed_hosts_are_served_and_no_other(settings: Settings) -> None:
    lab = secured(settings, host="0.0.0.0", allowed_hosts=["lab.example"])
    right = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(create_app(lab)) as c:
        assert c.get("/api/v1/tasks", headers={**right, "Host": "lab.example:8000"}).status_code == 200
        assert c.get("/api/v1/tasks", headers={**right, "Host": "localhost"}).status_code == 200
        assert c.get("/api/v1/tasks", headers={**right, "Host": "evil.example"}).status_code == 400
    bound = secured(settings, host="10.1.2.3", allowed_hosts=[])
    with TestClient(create_app(bound)) as c:  # the address it binds is one it answers to
        assert c.get("/api/v1/tasks", headers={**right, "Host": "10.1.2.3:8000"}).status_code == 200
        assert c.get("/api/v1/tasks", headers={**right, "Host": "testserver"}).status_code == 400


# --- the Origin check on mutating calls ----------------------------------------------------------------------


def test_a_write_sent_by_a_page_of_another_origin_gets_403(client: TestClient) -> None:
    for origin in ("http://evil.example", "http://testserver:8001", "https://testserver", "null"):
        response = client.post("/api/v1/jobs", json={"kind": "count"}, headers={"Origin": origin})
        assert response.status_code == 403, origin
    assert client.get("/api/v1/jobs").json()["count"] == 0
    assert (
        client.post("/api/v1/jobs", json={"kind": "count"}, headers={"Origin": "http://testserver"}).status_code == 201
    )
    assert client.post("/api/v1/jobs", json={"kind": "count"}).status_code == 201  # scripts send no Origin
    evil = {"Origin": "http://evil.example"}
    job_id = client.get("/api/v1/jobs").json()["data"][0]["id"]
    assert client.post(f"/api/v1/jobs/{job_id}/cancel", headers=evil).status_code == 403
    assert client.get(f"/api/v1/jobs/{job_id}").json()["status"] == "queued"
    assert client.patch("/api/v1/tasks/1", json={"description": "pwned"}, headers=evil).status_code == 403
    assert client.get("/api/v1/tasks/1").json()["description"] != "pwned"
    assert client.delete("/api/v1/episodes/1", headers=evil).status_code == 403
    # Reads are the browser's business: without CORS headers the other page cannot read the answer.
    assert client.get("/api/v1/jobs", headers=evil).json()["count"] == 2


# --- the viser websocket -------------------------------------------------------------------------------------


class Attached:
    """A tool that only notes which clients it was attached to (the teleop tool attaches the same way)."""

    title = "attached"

    def __init__(self) -> None:
        self.clients: list[int] = []

    def attach(self, client: viser.ClientHandle, tab: viser.GuiTabHandle) -> None:
        self.clients.append(client.client_id)

    def detach(self, client_id: int) -> None:
        pass

    def close(self) -> None:
        pass


@pytest.fixture
def viser_app(request: pytest.FixtureRequest, settings: Settings) -> Iterator[tuple[ViserApp, Attached]]:
    tool = Attached()
    app = ViserApp(settings.model_copy(update=getattr(request, "param", {})), [tool], port=free_port())
    yield app, tool
    app.close()


def viser_connect(
    port: int, *, origin: str | None, host: str | None = None, cookie: str | None = None
) -> websockets.sync.client.ClientConnection:
    """Open the viser websocket as a browser on page `origin` would; `host`: the name the browser resolved;
    `cookie`: the dashboard's session cookie the browser sends with it."""
    return websockets.sync.client.connect(
        f"ws://{host or '127.0.0.1'}:{port}/",
        sock=socket.create_connection(("127.0.0.1", port)),
        origin=websockets.Origin(origin) if origin else None,
        subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")],
        additional_headers={"Cookie": f"{COOKIE_NAME}={cookie}"} if cookie is not None else None,
    )


def report_camera(ws: websockets.sync.connection.Connection) -> None:
    """What a browser sends first; viser counts a client as connected once it has."""
    camera = {
        "type": "ViewerCameraMessage",
        "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [2.0, 0.0, 1.0],
        "fov": 0.9,
        "near": 0.01,
        "far": 100.0,
        "image_height": 900,
        "image_width": 1000,
        "look_at": [0.0, 0.0, 0.0],
        "up_direction": [0.0, 0.0, 1.0],
    }
    ws.send(msgspec.msgpack.encode(camera))


def test_the_viser_websocket_refuses_other_sites_and_admits_its_own_page(viser_app: tuple[ViserApp, Attached]) -> None:
    app, tool = viser_app
    for origin, host, status in (
        ("http://evil.example", None, 403),
        (f"http://evil.example:{app.port}", "evil.example", 400),  # DNS rebinding: same origin, foreign host
        ("null", None, 403),
        (f"http://127.0.0.1:{app.port + 1}", None, 403),
    ):
        with pytest.raises(InvalidStatus) as refused:
            viser_connect(app.port, origin=origin, host=host)
        assert refused.value.response.status_code == status, origin
    assert tool.clients == []

    with viser_connect(app.port, origin=f"http://127.0.0.1:{app.port}") as ws:
        report_camera(ws)
        wait_for(lambda: len(tool.clients) == 1, "the page's own websocket to be admitted")
    with viser_connect(app.port, origin=None, host="localhost") as ws:  # a script, not a page: no Origin
        report_camera(ws)
        wait_for(lambda: len(tool.clients) == 2, "a script's websocket to be admitted")


@pytest.mark.parametrize("viser_app", [{"api_token": TOKEN}], indirect=True)
def test_the_viser_gate_locks_out_an_address_that_guesses_tokens(
    viser_app: tuple[ViserApp, Attached], caplog: pytest.LogCaptureFixture
) -> None:
    app, tool = viser_app
    caplog.set_level(logging.WARNING, logger="vmc.viser")
    browser = SocketClient(app.port)
    try:
        wait_for(lambda: len(app.server.get_clients()) == 1, "the client to connect")
        handles = next(iter(app.server.get_clients().values())).gui._gui_input_handle_from_uuid.values()
        wait_for(lambda: len(handles) >= 2, "the gate's field and button")
        field = next(h for h in handles if h.label == "access token")
        unlock = next(h for h in handles if h.label == "unlock")
        assert isinstance(unlock, viser.GuiButtonHandle)

        def attempt(token: str) -> None:
            browser.set_value(field, token)
            browser.press(unlock)

        def misses() -> int:
            return caplog.text.count("gave a wrong token")

        for n in range(1, 6):
            attempt(f"guess-{n}")
            wait_for(lambda: misses() == n, f"wrong token {n}")  # noqa: B023  (waited for before n changes)
        attempt(TOKEN)  # the right token, from an address that is locked out now
        wait_for(lambda: "locked out" in caplog.text, "the lockout")
        assert tool.clients == []
    finally:
        browser.close()


def test_a_dashboard_session_opens_the_viser_gate_and_a_stale_cookie_does_not(settings: Settings, db: Database) -> None:
    """The browser that gave the token to the dashboard sends its session cookie to the viser port too: the app
    admits it without asking again. A cookie of no live session (revoked, made up) gets the gate."""
    from server.services.sessions import open_session as open_browser_session
    from server.services.sessions import revoke_all, session_valid

    with db.write() as s:
        revoked = open_browser_session(s, TOKEN)
    with db.write() as s:
        revoke_all(s)
    with db.write() as s:
        live = open_browser_session(s, TOKEN)
    tool = Attached()
    app = ViserApp(
        secured(settings), [tool], port=free_port(), session_valid=lambda cookie: session_valid(db, cookie, TOKEN)
    )
    origin = f"http://127.0.0.1:{app.port}"
    try:
        for stale in (revoked, "made-up"):
            with viser_connect(app.port, origin=origin, cookie=stale) as ws:
                report_camera(ws)
                wait_for(lambda: len(app.server.get_clients()) == 1, "the client to connect")
                handles = next(iter(app.server.get_clients().values())).gui._gui_input_handle_from_uuid.values()
                wait_for(lambda: any(h.label == "access token" for h in handles), "the gate")  # noqa: B023
                assert tool.clients == []
            wait_for(lambda: not app.server.get_clients(), "the client to leave")
        with viser_connect(app.port, origin=origin, cookie=live) as ws:
            report_camera(ws)
            wait_for(lambda: len(tool.clients) == 1, "the session's browser to be admitted without the token")
    finally:
        app.close()


# --- the token in the address, the redirect, the session cookie ----------------------------------------------


def test_the_redirect_after_the_token_stays_on_this_site(settings: Settings) -> None:
    with TestClient(create_app(secured(settings))) as c:
        for target, location in (
            (f"//evil.example/?token={TOKEN}", "/evil.example/"),
            (f"//evil.example/x?token={TOKEN}&a=1", "/evil.example/x?a=1"),
            (f"/%2F%2Fevil.example/?token={TOKEN}", "/evil.example/"),
            (f"/pages/jobs.html?token={TOKEN}", "/pages/jobs.html"),
        ):
            response = c.get(f"http://testserver{target}", follow_redirects=False)
            assert response.status_code == 303, target
            assert response.headers["location"] == location, target


def test_a_session_cookie_is_random_and_works_for_pages_and_api(settings: Settings) -> None:
    with TestClient(create_app(secured(settings))) as c:
        first = open_session(c).cookies[COOKIE_NAME]
        assert c.get("/api/v1/tasks").status_code == 200 and c.get("/").status_code == 200
        assert c.post("/api/v1/jobs", json={"kind": "count"}).status_code == 201
        c.cookies.clear()
        second = open_session(c).cookies[COOKIE_NAME]
        assert first != second and TOKEN not in first + second  # not a digest of the token: one per session
        c.cookies.set(COOKIE_NAME, first)
        assert c.get("/api/v1/tasks").status_code == 200  # the first browser's session lives on


def test_the_cookie_is_secure_over_https_and_behind_a_trusted_proxy_only(settings: Settings) -> None:
    def cookie(s: Settings, base_url: str = "http://testserver", **headers: str) -> str:
        with TestClient(create_app(s), base_url=base_url) as c:
            response = open_session(c, **headers)
            assert response.status_code == 303
            return response.headers["set-cookie"]

    https = {"X-Forwarded-Proto": "https"}
    assert "Secure" in cookie(secured(settings, trust_proxy=True), **https)
    assert "Secure" not in cookie(secured(settings), **https)  # anyone can send the header: not trusted by default
    assert "Secure" not in cookie(secured(settings, trust_proxy=True))
    assert "Secure" in cookie(secured(settings), base_url="https://testserver")


def test_repeated_wrong_tokens_get_429_with_retry_after(settings: Settings) -> None:
    with TestClient(create_app(secured(settings))) as c:
        assert open_session(c).status_code == 303  # this browser's session, before the guessing starts
        session = c.cookies[COOKIE_NAME]
        c.cookies.clear()
        for n in range(5):  # rotating X-Forwarded-For proves nothing unless VMC_TRUST_PROXY says so
            guess = {"Authorization": f"Bearer guess-{n}", "X-Forwarded-For": f"10.0.0.{n}"}
            assert c.get("/api/v1/tasks", headers=guess).status_code == 401
        locked = c.get("/api/v1/tasks", headers={"Authorization": f"Bearer {TOKEN}"})
        assert locked.status_code == 429 and int(locked.headers["Retry-After"]) >= 1, locked.text
        assert open_session(c).status_code == 429  # the page's ?token= is the same guess
        c.cookies.set(COOKIE_NAME, session)
        assert c.get("/api/v1/tasks").status_code == 200  # a session is no guess: its browser still gets in


def test_behind_a_trusted_proxy_its_forwarded_host_scheme_and_client_are_believed(settings: Settings) -> None:
    """nginx on the same machine: the browser's page is https://lab.example, the app sees 127.0.0.1:8000."""
    proxied = {
        "Host": "127.0.0.1:8000",
        "X-Forwarded-Host": "lab.example",
        "X-Forwarded-Proto": "https",
        "Origin": "https://lab.example",
    }
    behind = settings.model_copy(update={"allowed_hosts": ["lab.example", "testserver"], "trust_proxy": True})
    with TestClient(create_app(behind)) as c:
        assert c.post("/api/v1/jobs", json={"kind": "count"}, headers=proxied).status_code == 201
        assert c.get("/api/v1/tasks", headers={**proxied, "X-Forwarded-Host": "evil.example"}).status_code == 400
    with TestClient(create_app(settings.model_copy(update={"allowed_hosts": ["lab.example"]}))) as c:
        refused = c.post("/api/v1/jobs", json={"kind": "count"}, headers=proxied)
        assert refused.status_code == 403 and "VMC_TRUST_PROXY" in refused.json()["detail"]
    with TestClient(create_app(secured(behind))) as c:  # each browser behind the proxy is counted on its own
        for n in range(5):
            guess = {"Authorization": f"Bearer guess-{n}", "X-Forwarded-For": "198.51.100.7, 10.0.0.1"}
            assert c.get("/api/v1/tasks", headers=guess).status_code == 401
        again = {"Authorization": "Bearer guess", "X-Forwarded-For": "10.0.0.1"}
        assert c.get("/api/v1/tasks", headers=again).status_code == 429  # the entry the proxy wrote decides
        other = {"Authorization": "Bearer guess", "X-Forwarded-For": "10.0.0.2"}
        assert c.get("/api/v1/tasks", headers=other).status_code == 401


def test_the_lockout_doubles_with_each_further_miss_and_a_right_token_clears_it() -> None:
    now = [0.0]
    limiter = FailureLimiter(limit=5, window_s=60, lock_s=30, max_lock_s=3600, clock=lambda: now[0])
    for _ in range(4):
        limiter.failed("a")
    assert limiter.retry_after("a") is None  # four misses: still allowed
    limiter.failed("a")
    locks = [limiter.retry_after("a")]
    for _ in range(3):
        now[0] += locks[-1] or 0.0  # wait the lock out, then miss again
        limiter.failed("a")
        locks.append(limiter.retry_after("a"))
    assert locks == [30, 60, 120, 240]
    assert limiter.retry_after("b") is None  # per address
    now[0] += 240
    limiter.succeeded("a")
    limiter.failed("a")
    assert limiter.retry_after("a") is None
    for _ in range(100):
        limiter.failed("a")
    assert limiter.retry_after("a") == 3600  # capped


# --- a real `vmc serve`: its log, raw request lines, `vmc auth revoke`, restarts --------------------------------


class Serve:
    """`vmc serve` in a subprocess, stdout and stderr into one file."""

    def __init__(self, root: Path, token: str) -> None:
        self.root, self.port = root, free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = root / f"serve-{self.port}.log"
        env = {k: v for k, v in os.environ.items() if not k.startswith("VMC_")}
        env["VMC_API_TOKEN"] = token
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "server.cli", "serve", "--port", str(self.port), "--workers", "0", "--no-viser"],
                cwd=root,
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        wait_for(self._up, "vmc serve to answer", timeout_s=90)

    def _up(self) -> bool:
        assert self.proc.poll() is None, self.log.read_text()
        try:
            return httpx.get(f"{self.base}/api/v1/health", timeout=2).status_code == 401
        except httpx.TransportError:
            return False

    def raw(self, request_line: str) -> bytes:
        """Send one request line as written (no client normalizes it) and return the answer's head."""
        with socket.create_connection(("127.0.0.1", self.port)) as s:
            s.sendall(f"{request_line}\r\nHost: 127.0.0.1:{self.port}\r\nConnection: close\r\n\r\n".encode())
            return s.recv(65536)

    def stop(self) -> str:
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=60) == 0
        return self.log.read_text()


@pytest.mark.slow
def test_the_token_never_reaches_the_log_of_vmc_serve(tmp_path: Path) -> None:
    server = Serve(tmp_path, TOKEN)
    try:
        assert httpx.get(f"{server.base}/?token={TOKEN}&x=1", follow_redirects=False).status_code == 303
        assert httpx.get(f"{server.base}/?%74oken={TOKEN}", follow_redirects=False).status_code == 303
        assert httpx.get(f"{server.base}/api/v1/tasks?token={TOKEN}").status_code == 401
        assert httpx.get(f"{server.base}/?token=wrong-{TOKEN}").status_code == 401
        for target, location in (
            ("//evil.example/", b"/evil.example/"),
            ("/\\evil.example/", b"/evil.example/"),
            ("/%09/evil.example/", b"/%09/evil.example/"),  # a tab a browser would drop, kept encoded
        ):
            head = server.raw(f"GET {target}?token={TOKEN} HTTP/1.1")
            assert head.startswith(b"HTTP/1.1 303") and b"\r\nlocation: " + location + b"\r\n" in head, head
        rebound = httpx.get(f"{server.base}/api/v1/health", headers={"Host": "evil.example"})
        assert rebound.status_code == 400
    finally:
        output = server.stop()
    assert "token=<redacted>" in output  # the access log did print those requests
    assert TOKEN not in output


@pytest.mark.slow
def test_a_session_ends_with_vmc_auth_revoke_and_with_a_new_token(tmp_path: Path) -> None:
    server = Serve(tmp_path, TOKEN)
    try:
        with httpx.Client(base_url=server.base) as browser:
            assert browser.get(f"/?token={TOKEN}", follow_redirects=False).status_code == 303
            assert browser.get("/api/v1/tasks").status_code == 200
            revoke = subprocess.run(
                [sys.executable, "-m", "server.cli", "auth", "revoke"], cwd=tmp_path, capture_output=True, text=True
            )
            assert revoke.returncode == 0 and "revoked 1 session" in revoke.stdout, revoke.stderr
            assert browser.get("/api/v1/tasks").status_code == 401
            assert browser.get("/").status_code == 401
            assert browser.get(f"/?token={TOKEN}", follow_redirects=False).status_code == 303  # a new one
            assert browser.get("/api/v1/tasks").status_code == 200
            session = browser.cookies[COOKIE_NAME]
    finally:
        server.stop()

    server = Serve(tmp_path, "another-token")  # the same database, a new token
    try:
        assert httpx.get(f"{server.base}/api/v1/tasks", cookies={COOKIE_NAME: session}).status_code == 401
        assert httpx.get(f"{server.base}/api/v1/tasks", headers={"Authorization": "Bearer another-token"}).is_success
    finally:
        server.stop()
