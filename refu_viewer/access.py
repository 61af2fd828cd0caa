"""Who may talk to the viewer: Host and Origin checks on every HTTP request and WebSocket upgrade, and an
access token when the viewer is reachable from other machines (as Jupyter does).

Viser answers any page that can reach its port: binding to 127.0.0.1 keeps other machines out, not the
pages open in the user's own browser (a page on any site or local port can open ``ws://127.0.0.1:PORT``)
nor DNS rebinding (``evil.example`` re-resolved to 127.0.0.1 makes the viewer same-origin with it). The
rules, applied by :func:`check_request` before Viser sees the request:

- **Host** must name this viewer: a loopback name (``localhost``, ``127.0.0.1``, ``[::1]``), the address
  given to ``--host``, for a wildcard bind (``0.0.0.0``, ``::``) this machine's name and addresses, or a
  name given with ``--allow-host``; any port (an SSH tunnel may move it). This defeats DNS rebinding.
- **Origin**, when present, must be the same authority as the Host header (``http(s)://`` + Host): the
  viewer's own page always connects back to where it was loaded from, while a page on another site *or
  on another local port* is a different origin. The port is compared with the Host header's rather than
  the bound port, so a forwarded port still works. ``Origin: null`` (sandboxed frames, ``file://``) fails.
  A request without Origin passes this check: browsers always send Origin on WebSocket upgrades and on
  cross-origin requests, so only non-browser clients (curl, scripts) and the browser's own top-level page
  loads come without one; a local program could read the user's files anyway.
- **Token**, when required (``--host`` not loopback, or ``--require-token``): the ``token`` query
  parameter or the cookie set when the page was first loaded with it. A page load with a good token in
  its URL is redirected to the same URL without it, with the cookie set (HttpOnly, SameSite=Lax): the
  Viser client builds its WebSocket URL from the page's URL minus the query, and the cookie rides along.
  Lax rather than Strict: a Strict cookie is not sent on the redirect when the link was followed from
  another site (a chat, a notebook); cross-site WebSockets never get a Lax cookie, and Origin refuses them.

Anything else is answered ``403 Forbidden`` with a one-line reason, and logged once per reason.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import ipaddress
import logging
import secrets
import socket
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::"})
TOKEN_PARAM = "token"

log = logging.getLogger("refu_viewer.access")


@dataclass(frozen=True)
class AccessPolicy:
    """What :func:`check_request` accepts."""

    allowed_hosts: frozenset[str]
    """Host names / addresses (lower case, IPv6 without brackets) a request's Host header may name."""
    token: str | None = None
    """The access token, or None when none is required."""
    cookie_name: str = "refu-view-token"
    """Cookie holding the token after the first page load (named per port: cookies ignore ports)."""


@dataclass(frozen=True)
class Verdict:
    """What to do with one request."""

    allowed: bool
    reason: str = ""
    """Why it was refused (one line), empty when allowed."""
    redirect: str | None = None
    """Where to send a page load that carried the token in its URL (the same URL without it)."""


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    name = host.strip().strip("[]").lower().rstrip(".")
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    """A fresh random access token (URL-safe)."""
    return secrets.token_urlsafe(24)


def allowed_host_names(bind_host: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """The names a Host header may use for a server bound to ``bind_host``: the loopback names,
    ``bind_host`` itself, for a wildcard bind this machine's name and addresses, and ``extra``."""
    names = set(LOOPBACK_NAMES) | {_normal_host(h) for h in extra}
    bind = _normal_host(bind_host)
    if bind not in WILDCARD_HOSTS:
        names.add(bind)
        return frozenset(names)
    for name in (socket.gethostname(), socket.getfqdn()):
        names.add(_normal_host(name))
        try:
            names.update(_normal_host(str(info[4][0])) for info in socket.getaddrinfo(name, None))
        except OSError:
            pass
    names.update(_outbound_addresses())
    return frozenset(n for n in names if n)


def policy_for(bind_host: str, port: int, *, require_token: bool | None = None, extra_hosts: Iterable[str] = (),
               token: str | None = None) -> AccessPolicy:
    """The policy of a viewer bound to ``bind_host:port``: a token unless it is loopback-only (or
    ``require_token`` says otherwise; ``token`` gives the token instead of a random one)."""
    need = (not is_loopback(bind_host)) if require_token is None else require_token
    return AccessPolicy(allowed_hosts=allowed_host_names(bind_host, extra_hosts),
                        token=(token or new_token()) if need else None, cookie_name=f"refu-view-token-{port}")


def viewer_url(host: str, port: int, token: str | None) -> str:
    """``http://host:port`` (this machine's name for a wildcard bind), with ``/?token=`` when one is needed."""
    if _normal_host(host) in WILDCARD_HOSTS:
        host = socket.gethostname()
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"http://{host}:{port}" + ("" if token is None else f"/?{TOKEN_PARAM}={token}")


def check_request(policy: AccessPolicy, path: str, headers: Mapping[str, str], cookies: Iterable[str] = ()
                  ) -> Verdict:
    """Whether a request for ``path`` (with its query) with these ``headers`` may proceed (see the module
    docstring); ``cookies``: the values of its Cookie headers."""
    try:
        host, host_port = split_authority(headers.get("Host") or "")
    except ValueError:
        return Verdict(False, f"malformed Host header {headers.get('Host')!r}")
    if not host:
        return Verdict(False, "no Host header")
    if host not in policy.allowed_hosts:
        return Verdict(False, f"Host {host!r} is not this viewer's address (see --allow-host)")
    origin = headers.get("Origin")
    if origin is not None and not _same_origin(origin, host, host_port):
        return Verdict(False, f"Origin {origin!r} is not this viewer's page")
    if policy.token is None:
        return Verdict(True)
    url = urlsplit(path)
    query = parse_qsl(url.query, keep_blank_values=True)
    given = [v for k, v in query if k == TOKEN_PARAM]
    if given:
        if not hmac.compare_digest(given[-1].encode(), policy.token.encode()):
            return Verdict(False, "wrong access token: open the URL refu-view printed")
        if headers.get("Upgrade", "").lower() == "websocket":
            return Verdict(True)
        rest = urlencode([(k, v) for k, v in query if k != TOKEN_PARAM])
        return Verdict(True, redirect=(url.path or "/") + (f"?{rest}" if rest else ""))
    cookie = _cookie(cookies, policy.cookie_name)
    if cookie is not None and hmac.compare_digest(cookie.encode(), policy.token.encode()):
        return Verdict(True)
    return Verdict(False, "access token required: open the URL refu-view printed (it ends in ?token=...)")


def split_authority(value: str) -> tuple[str, int | None]:
    """``"Host:port"`` / ``"[v6]:port"`` -> (lower-case host without brackets, port or None)."""
    text = value.strip().lower()
    if text.startswith("["):
        end = text.find("]")
        if end < 0:
            raise ValueError(value)
        host, rest = text[1:end], text[end + 1:]
        if rest and not rest.startswith(":"):
            raise ValueError(value)
        port = rest[1:]
    elif text.count(":") > 1:
        raise ValueError(value)  # a bare IPv6 address is not a valid Host
    else:
        host, _, port = text.partition(":")
    if port and not (port.isdigit() and 0 < int(port) < 65536):
        raise ValueError(value)
    return _normal_host(host), int(port) if port else None


def install(server: Any, policy: AccessPolicy) -> None:
    """Put :func:`check_request` in front of ``server``'s (a running ``viser.ViserServer``) HTTP handler,
    then drop any connection made before it was in place (clients reconnect through the checks).

    Viser 1.1.1 has no hook for this: its ``websockets`` server object lives in the server thread's
    ``start_server`` coroutine, whose ``process_request`` is read afresh for every connection. Raises
    ``RuntimeError`` when it cannot be found (a Viser whose internals changed): better no viewer than an
    unguarded one."""
    websock = server._websock_server
    loop = websock._background_event_loop

    async def patch() -> bool:
        import websockets.asyncio.server as ws_server

        for task in asyncio.all_tasks():
            frame = getattr(task.get_coro(), "cr_frame", None)
            serving = None if frame is None else frame.f_locals.get("serve_future")
            if isinstance(serving, ws_server.Server):
                serving.process_request = guarded(policy, serving.process_request)
                return True
        return False

    if loop is None or not asyncio.run_coroutine_threadsafe(patch(), loop).result(10):
        raise RuntimeError("refu-view: cannot install the Origin/Host checks in this Viser version")
    websock.disconnect_all_clients()


def guarded(policy: AccessPolicy, inner: Callable | None) -> Callable:
    """A websockets ``process_request`` that answers 403 (or the token redirect) itself and otherwise
    hands the request to ``inner`` (Viser's file server; None: accept the upgrade)."""
    refused: set[str] = set()

    def process_request(connection: Any, request: Any) -> Any:
        try:
            verdict = check_request(policy, request.path, request.headers, request.headers.get_all("Cookie"))
        except LookupError:  # a header given twice (websockets' MultipleValuesError)
            verdict = Verdict(False, "a Host, Origin or Upgrade header given twice")
        if not verdict.allowed:
            if verdict.reason not in refused and len(refused) < 64:
                refused.add(verdict.reason)
                log.warning("refu-view: refused a request: %s", verdict.reason)
            return connection.respond(http.HTTPStatus.FORBIDDEN, f"refu-view: forbidden: {verdict.reason}\n")
        if verdict.redirect is not None:
            response = connection.respond(http.HTTPStatus.SEE_OTHER, "")
            response.headers["Location"] = verdict.redirect
            response.headers["Set-Cookie"] = (f"{policy.cookie_name}={policy.token}; Path=/; HttpOnly; "
                                              f"SameSite=Lax")
            response.headers["Cache-Control"] = "no-store"
            return response
        return None if inner is None else inner(connection, request)

    return process_request


def _same_origin(origin: str, host: str, host_port: int | None) -> bool:
    url = urlsplit(origin.strip().lower())
    if url.scheme not in ("http", "https") or not url.netloc:
        return False
    try:
        o_host, o_port = split_authority(url.netloc)
    except ValueError:
        return False
    default = 443 if url.scheme == "https" else 80
    return o_host == host and (o_port or default) == (host_port or default)


def _cookie(headers: Iterable[str], name: str) -> str | None:
    for header in headers:
        for part in header.split(";"):
            key, sep, value = part.strip().partition("=")
            if sep and key == name:
                return value.strip().strip('"')
    return None


def _normal_host(host: str) -> str:
    return host.strip().strip("[]").lower().rstrip(".")


def _outbound_addresses() -> set[str]:
    """The addresses this machine uses to reach other networks (no packet is sent)."""
    out = set()
    for family, target in ((socket.AF_INET, ("192.0.2.1", 9)), (socket.AF_INET6, ("2001:db8::1", 9))):
        try:
            with socket.socket(family, socket.SOCK_DGRAM) as s:
                s.connect(target)
                out.add(_normal_host(s.getsockname()[0]))
        except OSError:
            pass
    return out
