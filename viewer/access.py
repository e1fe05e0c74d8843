"""Who may open the viewer: access tokens, named users, and the proxy that checks them.

viser has no authentication of its own, so when access is restricted viser listens on loopback
only (an ephemeral port) and :class:`AuthProxy` serves the address users open. The proxy lets a
request through only with a valid token, from ``?token=...`` in the address (it then sets a
cookie, which the page's own requests and its websocket carry) or from that cookie; anything
else gets ``401`` and no byte of the viewer: no page, no map data, no frames, no downloads, no
way to change anything (every change goes over the websocket).

A token names its user (``--users FILE``) or is one shared token whose holders type their name.
The proxy hands the user to the viewer with the websocket it opens to viser: a one-time key in
a request header, which :meth:`Access.user_of` redeems when viser reports the connection. A
connection to viser's loopback port that did not come through the proxy has no key and gets no
session.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import http.cookies
import ipaddress
import secrets
import threading
import time
import tomllib
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import viser
import websockets
from websockets.asyncio.client import connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from backend.errors import MapreviewError

COOKIE = "mapreview_token"
#: The header carrying the proxy's one-time key to viser (set by the proxy only; a browser's own
#: value is dropped).
SESSION_HEADER = "X-Mapreview-Session"
#: Seconds a key handed over by the proxy waits for its viser connection.
PENDING_S = 60.0
#: The largest websocket message passed on (viser's own limit).
MAX_MESSAGE = 50 * 1024 * 1024


@dataclass(frozen=True)
class User:
    """Who a browser is. ``name`` None: not named by its token (loopback, or a shared token), so
    the browser types its name and may change anything; an ``admin`` may change anything too;
    any other user changes only what they wrote."""

    name: str | None
    admin: bool = False

    @property
    def may_change_anything(self) -> bool:
        return self.name is None or self.admin


@dataclass
class Access:
    """The tokens that open the viewer (token -> user); none: open to whoever reaches it."""

    tokens: dict[str, User] = field(default_factory=dict)
    #: One-time key -> (user, when handed over, time.monotonic()); a key not redeemed within
    #: ``PENDING_S`` (its viser connection failed) is dropped.
    _pending: dict[str, tuple[User, float]] = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def required(self) -> bool:
        return bool(self.tokens)

    @property
    def shared_token(self) -> str | None:
        """The one token of a shared-token viewer (None with named users or no tokens)."""
        if len(self.tokens) == 1:
            ((token, user),) = self.tokens.items()
            if user.name is None:
                return token
        return None

    def identify(self, token: str | None) -> User | None:
        """The user a token names (compared in constant time), None for no or a wrong token."""
        if not token:
            return None
        found = None
        for known, user in self.tokens.items():
            if hmac.compare_digest(known.encode(), token.encode()):
                found = user
        return found

    def hand_over(self, user: User) -> str:
        """A one-time key under which the viewer will find ``user`` (:meth:`user_of`)."""
        key, now = secrets.token_urlsafe(24), time.monotonic()
        with self._lock:
            for old in [k for k, (_, at) in self._pending.items() if now - at > PENDING_S]:
                del self._pending[old]
            self._pending[key] = (user, now)
        return key

    def user_of(self, server: viser.ViserServer, client: viser.ClientHandle) -> User | None:
        """Who the browser behind ``client`` is: everyone is an unnamed user when no token is
        required; otherwise the user the proxy handed over with this connection, or None (it did
        not come through the proxy)."""
        if not self.required:
            return User(None)
        key = _handshake_headers(server, client).get(SESSION_HEADER)
        with self._lock:
            found = self._pending.pop(key, None) if key else None
        return found[0] if found else None

    @classmethod
    def from_options(cls, host: str, token: str | None = None, users: str | Path | None = None) -> Access:
        """The access a ``view`` gets: ``users`` (a TOML file, :func:`read_users`) or ``token``
        (one shared token) when given; else a generated shared token on any address but
        loopback, and none on loopback."""
        if users is not None and token is not None:
            raise MapreviewError("give --users or --token, not both (with --users each user has a token)")
        if users is not None:
            return cls(read_users(Path(users)))
        if token is not None:
            if len(token) < 8:
                raise MapreviewError("--token: use at least 8 characters (or leave it out to have one generated)")
            return cls({token: User(None)})
        return cls() if is_loopback(host) else cls({secrets.token_urlsafe(16): User(None)})


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def read_users(path: Path) -> dict[str, User]:
    """token -> user from a TOML file of users, each ``name = "TOKEN"`` or a table
    ``[name]`` with ``token = "..."`` and optionally ``admin = true``.

    Raises:
        MapreviewError: the file is missing or not TOML, a user has no token (or one shorter
            than 8 characters), or two users share one.
    """
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise MapreviewError(f"{path}: cannot read the users file ({exc.strerror or exc})") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MapreviewError(f"{path}: not a TOML users file ({exc})") from exc
    tokens: dict[str, User] = {}
    for name, entry in raw.items():
        token, admin = (entry, False) if isinstance(entry, str) else \
            (entry.get("token"), entry.get("admin", False)) if isinstance(entry, dict) else (None, False)
        if not isinstance(token, str) or len(token) < 8:
            raise MapreviewError(f"{path}: user {name!r} needs a token of at least 8 characters "
                                 f"({name} = \"TOKEN\", or [{name}] with token = \"TOKEN\")")
        if not isinstance(admin, bool):
            raise MapreviewError(f"{path}: user {name!r}: admin is true or false, not {admin!r}")
        if not name.strip():
            raise MapreviewError(f"{path}: a user with an empty name")
        if token in tokens:
            raise MapreviewError(f"{path}: users {tokens[token].name!r} and {name!r} have the same token")
        tokens[token] = User(name.strip(), admin)
    if not tokens:
        raise MapreviewError(f"{path}: no users (one line per user: name = \"TOKEN\")")
    return tokens


def _handshake_headers(server: viser.ViserServer, client: viser.ClientHandle) -> Headers:
    """The HTTP headers of the websocket handshake behind ``client``. viser keeps them on its
    connection object only (private; the viser version is pinned in pyproject.toml, and
    tests/viewer/test_access.py fails if this stops finding them)."""
    connection = server._websock_server._live_connections.get(client.client_id)  # noqa: SLF001
    return connection.request.headers if connection is not None and connection.request else Headers()


class AuthProxy:
    """Serves ``host:port`` for the viser server on loopback ``upstream_port``, letting through only
    requests with a valid token (module doc). Runs in its own thread until :meth:`stop`."""

    def __init__(self, access: Access, host: str, port: int, upstream_port: int):
        self.access, self.host, self.upstream = access, host, f"127.0.0.1:{upstream_port}"
        self.port = port
        self._loop = asyncio.new_event_loop()
        self._stopped: asyncio.Event | None = None
        ready, failed = threading.Event(), []
        self._thread = threading.Thread(target=self._run, args=(ready, failed), name="auth-proxy", daemon=True)
        self._thread.start()
        ready.wait(30)
        if failed:
            raise MapreviewError(f"cannot serve on {host}:{port}: {failed[0]}")

    def _run(self, ready: threading.Event, failed: list) -> None:
        asyncio.set_event_loop(self._loop)

        async def main() -> None:
            self._stopped = asyncio.Event()
            try:
                server = await serve(self._relay, self.host, self.port, process_request=self._check,
                                     select_subprotocol=_viser_subprotocol, max_size=MAX_MESSAGE, compression=None)
            except OSError as exc:
                failed.append(exc.strerror or str(exc))
                ready.set()
                return
            self.port = server.sockets[0].getsockname()[1]
            ready.set()
            async with server:
                await self._stopped.wait()

        self._loop.run_until_complete(main())
        self._loop.close()

    def stop(self) -> None:
        if self._stopped is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join(10)

    # -- requests ------------------------------------------------------------------------------------
    def _user(self, request: Request) -> tuple[User | None, str | None]:
        """The request's user and, when the token came in the address, that token (to be set as
        the cookie)."""
        query = parse_qs(urlsplit(request.path).query).get("token", [])
        if query:
            user = self.access.identify(query[0])
            return user, query[0] if user is not None else None
        cookie = http.cookies.SimpleCookie()
        try:
            cookie.load(request.headers.get("Cookie", ""))
        except http.cookies.CookieError:
            return None, None
        morsel = cookie.get(COOKIE)
        return self.access.identify(morsel.value if morsel else None), None

    async def _check(self, connection: ServerConnection, request: Request) -> Response | None:
        user, from_address = self._user(request)
        if user is None:
            return _text(http.HTTPStatus.UNAUTHORIZED,
                         "mapreview: this viewer needs an access token. Open the address `mapreview view` "
                         "printed (it ends in ?token=...), or ask whoever runs it for your token.\n")
        if request.headers.get("Upgrade", "").lower() == "websocket":
            origin = request.headers.get("Origin")
            if origin and urlsplit(origin).netloc != request.headers.get("Host"):
                return _text(http.HTTPStatus.FORBIDDEN, "mapreview: a page of another site may not open the viewer.\n")
            return None  # on to _relay
        status, headers, body = await asyncio.to_thread(self._fetch, request)
        if from_address:
            headers["Set-Cookie"] = f"{COOKIE}={from_address}; Path=/; HttpOnly; SameSite=Strict"
        return Response(status, http.HTTPStatus(status).phrase, headers, body)

    def _fetch(self, request: Request) -> tuple[int, Headers, bytes]:
        """The page or asset from viser (it serves static files only)."""
        path = urlsplit(request.path).path or "/"
        ask = urllib.request.Request(f"http://{self.upstream}{path}",
                                     headers={"Accept-Encoding": request.headers.get("Accept-Encoding", "identity")})
        try:
            with urllib.request.urlopen(ask, timeout=30) as r:
                status, body, got = r.status, r.read(), r.headers
        except urllib.error.HTTPError as exc:
            status, body, got = exc.code, exc.read(), exc.headers
        except OSError as exc:
            return 502, Headers({"Content-Type": "text/plain"}), f"mapreview: the viewer did not answer ({exc})\n".encode()
        headers = Headers({k: got[k] for k in ("Content-Type", "Content-Encoding") if got.get(k)})
        headers["Content-Length"] = str(len(body))
        return status, headers, body

    async def _relay(self, browser: ServerConnection) -> None:
        """Pass one browser's websocket on to viser, with the key naming its user."""
        user, _ = self._user(browser.request)
        if user is None:  # checked in _check; a second look costs nothing
            await browser.close(1008, "access token required")
            return
        headers = {SESSION_HEADER: self.access.hand_over(user)}
        subprotocols = [browser.subprotocol] if browser.subprotocol else None
        try:
            async with connect(f"ws://{self.upstream}/", additional_headers=headers, subprotocols=subprotocols,
                               max_size=MAX_MESSAGE, compression=None, open_timeout=30) as viser_side:
                await _pipe_both(browser, viser_side)
        except (OSError, websockets.exceptions.WebSocketException):
            await browser.close(1011, "the viewer is not answering")


async def _pipe_both(a, b) -> None:
    """Copy messages both ways until either side closes; then close the other."""

    async def pipe(src, dst) -> None:
        try:
            async for message in src:
                await dst.send(message)
        except websockets.exceptions.ConnectionClosed:
            pass
        finally:
            await dst.close()

    await asyncio.gather(pipe(a, b), pipe(b, a))


def _viser_subprotocol(connection: ServerConnection, offered) -> str | None:
    return next((p for p in offered if p.startswith("viser-v")), None)


def _text(status: http.HTTPStatus, text: str) -> Response:
    body = text.encode()
    return Response(status.value, status.phrase,
                    Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body))}), body)
