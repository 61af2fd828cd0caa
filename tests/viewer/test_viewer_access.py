"""Who may talk to the viewer (``refu_viewer.access``): the Host/Origin/token rules on their own, then on a
live Viser server through raw HTTP requests and WebSocket upgrades (no browser: see test_viewer_browser for
pages in Chromium)."""

from __future__ import annotations

import http.client
import socket

import pytest
import viser
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from refu_viewer import access
from refu_viewer.snapshot import free_port

PROTOCOL = f"viser-v{viser.__version__}"
LOCAL = access.AccessPolicy(allowed_hosts=access.allowed_host_names("127.0.0.1"))
TOKEN = access.AccessPolicy(allowed_hosts=access.allowed_host_names("127.0.0.1"), token="s3cret",
                            cookie_name="refu-view-token-8080")


def test_host_must_name_this_viewer():
    ok = access.check_request(LOCAL, "/", {"Host": "127.0.0.1:8080"})
    assert ok.allowed
    for host in ("localhost:9999", "[::1]:8080", "LOCALHOST", "127.0.0.1"):
        assert access.check_request(LOCAL, "/", {"Host": host}).allowed, host
    for host in ("evil.example", "evil.example:8080", "127.0.0.2:8080", "", "[::1", "a:b:c"):
        verdict = access.check_request(LOCAL, "/", {"Host": host})
        assert not verdict.allowed and verdict.reason, host
    assert not access.check_request(LOCAL, "/", {}).allowed


def test_origin_must_be_the_page_the_host_header_names():
    def allowed(origin, host="127.0.0.1:8080"):
        return access.check_request(LOCAL, "/", {"Host": host, "Origin": origin}).allowed

    assert allowed("http://127.0.0.1:8080") and allowed("http://localhost:9000", host="localhost:9000")
    assert allowed("http://[::1]:8080", host="[::1]:8080") and allowed("http://localhost", host="localhost")
    assert not allowed("http://evil.example")
    assert not allowed("http://127.0.0.1:3000")  # another local port is another origin
    assert not allowed("http://localhost:8080")  # another name, another origin
    assert not allowed("null") and not allowed("file://") and not allowed("chrome-extension://abc")
    assert access.check_request(LOCAL, "/", {"Host": "127.0.0.1:8080"}).allowed  # no Origin: not a web page


def test_the_token_comes_from_the_query_or_the_cookie():
    host = {"Host": "127.0.0.1:8080"}
    assert not access.check_request(TOKEN, "/", host).allowed
    assert not access.check_request(TOKEN, "/?token=wrong", host).allowed
    page = access.check_request(TOKEN, "/?darkMode&token=s3cret", host)
    assert page.allowed and page.redirect == "/?darkMode="
    upgrade = access.check_request(TOKEN, "/?token=s3cret", {**host, "Upgrade": "websocket"})
    assert upgrade.allowed and upgrade.redirect is None
    assert access.check_request(TOKEN, "/", host, ["a=b; refu-view-token-8080=s3cret"]).allowed
    assert not access.check_request(TOKEN, "/", host, ["refu-view-token-8081=s3cret"]).allowed
    evil = access.check_request(TOKEN, "/?token=s3cret", {"Host": "evil.example"})
    assert not evil.allowed  # the token does not excuse a wrong Host


def test_only_loopback_binds_go_without_a_token():
    assert access.policy_for("127.0.0.1", 8080).token is None
    assert access.policy_for("localhost", 8080).token is None
    assert access.policy_for("127.0.0.1", 8080, require_token=True).token
    for host in ("0.0.0.0", "::", "192.168.1.20", "myhost.lan"):
        policy = access.policy_for(host, 8080)
        assert policy.token and len(policy.token) >= 24, host
    wide = access.policy_for("0.0.0.0", 8080, extra_hosts=["viewer.example"])
    assert {"localhost", "viewer.example", socket.gethostname().lower()} <= wide.allowed_hosts
    assert access.policy_for("192.168.1.20", 8080).allowed_hosts == access.LOOPBACK_NAMES | {"192.168.1.20"}


@pytest.fixture(scope="module")
def guarded_server():
    """A bare Viser server with the checks installed (token required), and its port."""
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    policy = access.policy_for("127.0.0.1", server.get_port(), require_token=True, token="tok-123")
    access.install(server, policy)
    yield server, policy
    server.stop()


def _get(port: int, path: str, headers: dict[str, str]) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
    for key, value in headers.items():
        conn.putheader(key, value)
    conn.endheaders()
    response = conn.getresponse()
    response.read()
    return response


def _handshake(port: int, headers: dict[str, str]) -> int:
    """The status of a raw WebSocket upgrade request with exactly these ``headers`` (Host included)."""
    upgrade = {"Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Version": "13",
               "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Protocol": PROTOCOL}
    return _get(port, "/", {**upgrade, **headers}).status


def _upgrade(port: int, path: str = "", headers: dict[str, str] | None = None) -> int:
    """101 when the WebSocket opens (and the first state arrives), else the HTTP status of the refusal."""
    try:
        with connect(f"ws://127.0.0.1:{port}{path}", subprotocols=[PROTOCOL], additional_headers=headers or {},
                     open_timeout=5) as ws:
            ws.recv(timeout=5)
            return 101
    except InvalidStatus as err:
        return err.response.status_code


def test_a_live_server_refuses_foreign_hosts_origins_and_missing_tokens(guarded_server):
    server, policy = guarded_server
    port = server.get_port()
    own = f"127.0.0.1:{port}"
    assert _get(port, "/", {"Host": "evil.example"}).status == 403
    assert _get(port, "/", {"Host": own}).status == 403  # no token
    assert _get(port, "/?token=nope", {"Host": own}).status == 403
    first = _get(port, "/?token=tok-123", {"Host": own})
    assert first.status == 303 and first.getheader("Location") == "/"
    cookie = first.getheader("Set-Cookie")
    assert cookie.startswith(f"{policy.cookie_name}=tok-123;") and "HttpOnly" in cookie and "SameSite=Lax" in cookie
    page = _get(port, "/", {"Host": own, "Cookie": cookie.split(";")[0]})
    assert page.status == 200 and page.getheader("Content-Type").startswith("text/html")

    with_cookie = {"Cookie": f"{policy.cookie_name}=tok-123"}
    assert _handshake(port, {"Origin": "http://evil.example", "Host": "evil.example", **with_cookie}) == 403
    assert _handshake(port, {"Origin": f"http://{own}", "Host": own, **with_cookie}) == 101
    assert _upgrade(port, headers={"Origin": "http://evil.example", **with_cookie}) == 403
    assert _upgrade(port, headers={"Origin": "http://127.0.0.1:3000", **with_cookie}) == 403
    assert _upgrade(port, headers={"Origin": f"http://{own}"}) == 403  # no token
    assert _upgrade(port, headers={"Origin": f"http://{own}", **with_cookie}) == 101
    assert _upgrade(port, "/?token=tok-123") == 101  # a script passing the token in the URL


def test_a_loopback_viewer_needs_no_token_but_still_checks_origins():
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        access.install(server, access.policy_for("127.0.0.1", server.get_port()))
        port = server.get_port()
        assert _get(port, "/", {"Host": f"localhost:{port}"}).status == 200
        assert _upgrade(port, headers={"Origin": f"http://127.0.0.1:{port}"}) == 101
        assert _handshake(port, {"Origin": "http://evil.example", "Host": "evil.example"}) == 403
        assert _upgrade(port, headers={"Origin": "http://evil.example"}) == 403
    finally:
        server.stop()


def test_a_viewer_on_every_interface_prints_a_token_url_and_requires_it(viewer_checkpoint):
    from refu.pipeline import Reconstructor
    from refu_viewer.app import ViewerApp

    app = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint), host="0.0.0.0", port=free_port())
    try:
        assert app.token and app.url == f"http://{socket.gethostname()}:{app.port}/?token={app.token}"
        assert app.url_for("127.0.0.1") == f"http://127.0.0.1:{app.port}/?token={app.token}"
        own = {"Host": f"127.0.0.1:{app.port}"}
        assert _get(app.port, "/", own).status == 403
        assert _get(app.port, f"/?token={app.token}", own).status == 303
        assert _get(app.port, f"/?token={app.token}", {"Host": "evil.example"}).status == 403
    finally:
        app.close()
