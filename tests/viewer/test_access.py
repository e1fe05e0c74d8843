"""Access control of the viewer (:mod:`viewer.access`): the token proxy, named users, what the
server lets each change, and user text shown as text."""

from __future__ import annotations

import time
import urllib.error
import urllib.request

import pytest
from conftest import VIEWPORT, Ui, free_port, wait_for
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from backend.errors import MapreviewError
from backend.review import Annotation, list_annotations, save_annotation
from viewer.access import Access, User, is_loopback, read_users
from viewer.markup import md_text

ALICE, BOB, CAROL = "alice-token-1234", "bob-token-5678", "carol-token-9012"
TRAP = '<img src=x onerror="window.__xss=1">**loud** [link](http://x)'


def test_tokens_are_required_off_loopback_and_users_files_are_checked(tmp_path):
    assert not Access.from_options("127.0.0.1").required and not Access.from_options("localhost").required
    generated = Access.from_options("0.0.0.0")
    assert generated.required and len(generated.shared_token) >= 16
    assert Access.from_options("0.0.0.0").shared_token != generated.shared_token  # not a fixed one
    assert Access.from_options("127.0.0.1", token="my-own-token").shared_token == "my-own-token"
    assert is_loopback("::1") and not is_loopback("192.168.1.20") and not is_loopback("example.org")
    users = tmp_path / "users.toml"
    users.write_text(f'alice = "{ALICE}"\n[carol]\ntoken = "{CAROL}"\nadmin = true\n')
    assert read_users(users) == {ALICE: User("alice"), CAROL: User("carol", admin=True)}
    access = Access.from_options("0.0.0.0", users=users)
    assert access.identify(CAROL) == User("carol", True) and access.identify("carol") is None
    assert access.identify(None) is None and access.shared_token is None
    for text, message in ((f'alice = "{ALICE}"\nbob = "{ALICE}"\n', "have the same token"),
                          ('alice = "short"\n', "token of at least 8 characters"),
                          ('alice = \n', "not a TOML users file"),
                          ("", "no users"),
                          (f'[alice]\ntoken = "{ALICE}"\nadmin = "yes"\n', "admin is true or false")):
        users.write_text(text)
        with pytest.raises(MapreviewError, match=message) as err:
            read_users(users)
        assert str(users) in str(err.value)
    with pytest.raises(MapreviewError, match="cannot read the users file"):
        read_users(tmp_path / "missing.toml")
    with pytest.raises(MapreviewError, match="not both"):
        Access.from_options("0.0.0.0", token="abcdefghij", users=users)


def test_user_text_renders_as_that_text_in_markdown():
    assert md_text(TRAP) == ('&lt;img src\\=x onerror\\=\\"window\\.\\_\\_xss\\=1\\"&gt;\\*\\*loud\\*\\* '
                             '\\[link\\]\\(http\\://x\\)')
    assert md_text("two\nlines") == "two lines"


@pytest.fixture(scope="module")
def guarded(viewer_ws):
    from viewer.app import Viewer

    access = Access({ALICE: User("alice"), BOB: User("bob"), CAROL: User("carol", admin=True)})
    v = Viewer(viewer_ws, port=free_port(), site="demo", version="v1", point_budget=60_000, mesh_budget=40_000,
               access=access)
    yield v
    v.stop()


def _status(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


@pytest.mark.slow
def test_without_a_token_a_browser_gets_nothing_and_with_one_it_is_its_user(guarded, browser, viewer_ws, screenshots):
    base = guarded.url
    assert "token" not in base  # named users: no shared token in the address
    # No or a wrong token: 401 and not a byte of the viewer, over HTTP or the websocket.
    for url in (base, f"{base}/?token=wrong-token-000", f"{base}/assets/index.js"):
        status, body = _status(url)
        assert status == 401 and b"needs an access token" in body and b"<script" not in body
    ws_url = base.replace("http://", "ws://")
    with pytest.raises(InvalidStatus) as refused:
        connect(ws_url, subprotocols=["viser-v1.1.1"], open_timeout=10)
    assert refused.value.response.status_code == 401
    # Viser's own loopback port, reached without the proxy: a connection but no session, no map.
    before = set(guarded.sessions)
    import viser

    with connect(f"ws://127.0.0.1:{guarded.server.get_port()}", subprotocols=[f"viser-v{viser.__version__}"],
                 open_timeout=10):
        time.sleep(2.0)
        assert set(guarded.sessions) == before
    status, page = _status(f"{base}/?token={BOB}")
    assert status == 200 and b"<script" in page

    # Alice wrote an annotation whose title is markup; Bob opens it.
    ann = save_annotation(viewer_ws, "demo", "v1", Annotation(kind="note", points=[], title=TRAP, author="alice"),
                          editor="alice", own_only=True)
    context = browser.new_context(viewport=VIEWPORT)
    try:
        bob = Ui(context.new_page(), guarded, screenshots, url=f"{base}/?token={BOB}")
        assert bob.session.user == User("bob") and bob.session.author_name == "bob"
        name_field = bob.field("Your name")
        assert name_field.input_value() == "bob" and name_field.is_disabled()
        # A page opened later in the same browser needs no token in its address: the cookie has it.
        again = Ui(context.new_page(), guarded, screenshots, url=base)
        assert again.session.user == User("bob")
        again.page.close()

        bob.page.get_by_role("tab", name="Annotate").click()
        pick = f"{TRAP} · {ann.annotation_id[:6]}"
        wait_for(lambda: pick in bob.session.annotate.pick.options, 10, "alice's annotation in bob's list")
        bob.choose("Annotation", pick)
        wait_for(lambda: bob.session.annotate.pick.value == pick, 5, "the annotation picked")
        # Shown as its text: no image element made of it, no script run, the asterisks kept.
        wait_for(lambda: bob.page.get_by_text('<img src=x onerror="window.__xss=1">**loud**', exact=False).count()
                 >= 1, 10, "the title as text")
        assert bob.page.locator('img[src="x"]').count() == 0
        assert bob.page.evaluate("window.__xss") is None
        # The server refuses bob's deletion of alice's annotation, and says why.
        bob.button("delete").click()
        wait_for(lambda: bob.page.get_by_text("only alice or an admin may delete it", exact=False).count() >= 1, 10,
                 "the refusal")
        bob.page.screenshot(path=str(screenshots / "20-not-yours.png"))
        assert [a.annotation_id for a in list_annotations(viewer_ws, "demo", "v1")] == [ann.annotation_id]
    finally:
        context.close()

    # Carol, an admin, may delete it.
    context = browser.new_context(viewport=VIEWPORT)
    try:
        carol = Ui(context.new_page(), guarded, screenshots, url=f"{base}/?token={CAROL}")
        carol.page.get_by_role("tab", name="Annotate").click()
        wait_for(lambda: pick in carol.session.annotate.pick.options, 10, "the annotation in carol's list")
        carol.choose("Annotation", pick)
        wait_for(lambda: carol.session.annotate.pick.value == pick, 5, "the annotation picked")
        carol.button("delete").click()
        wait_for(lambda: list_annotations(viewer_ws, "demo", "v1") == [], 10, "the admin's deletion")
    finally:
        context.close()
