"""Medium finding: the viser 3D port needed no sign-in and checked no Origin — a websocket
from ``http://evil.example`` received the patient's scene. Now the view needs the server's
secret (handed only to signed-in users by ``GET /utils/viewer``), and a websocket must come
from the view's own origin."""

from __future__ import annotations

import httpx
import pytest
import viser
import websockets.sync.client as ws_client
from _service_support import LiveServer, add_users, free_port, http_login, make_settings
from websockets.exceptions import InvalidStatus

API = "/api/v1"


@pytest.fixture
def server(tmp_path):
    settings = make_settings(tmp_path, viewer_enabled=True, viewer_port=free_port())
    with LiveServer(settings) as live:
        add_users(live.app)
        yield live


def _ws(url: str, origin: str, cookie: str | None = None):
    headers = {"Cookie": cookie} if cookie else None
    return ws_client.connect(
        url,
        origin=origin,
        additional_headers=headers,
        subprotocols=[f"viser-v{viser.__version__}"],
        open_timeout=10,
    )


def test_viewer_needs_the_secret_and_its_own_origin(server):
    assert httpx.get(f"{server.url}{API}/utils/viewer").status_code == 401
    status = httpx.get(f"{server.url}{API}/utils/viewer", headers=http_login(server.url)).json()
    assert status["enabled"]
    base, access = status["url"], status["access_url"]
    assert access.startswith(base) and "exotwin_viewer=" in access
    # without the secret: nothing, not even the page
    assert httpx.get(base + "/").status_code == 403
    ws_url = base.replace("http", "ws")
    for origin, cookie in (
        ("http://evil.example", None),
        (base, None),
    ):
        with pytest.raises(InvalidStatus) as refused:
            _ws(ws_url, origin, cookie)
        assert refused.value.response.status_code == 403
    # with the secret: the page loads and sets the cookie the websocket then carries
    page = httpx.get(access)
    assert page.status_code == 200 and "exotwin_viewer" in page.headers["set-cookie"]
    cookie = page.headers["set-cookie"].split(";")[0]
    with pytest.raises(InvalidStatus) as refused:
        _ws(ws_url, "http://evil.example", cookie)  # a foreign page, even with the cookie
    assert refused.value.response.status_code == 403
    with _ws(ws_url, base, cookie) as conn:  # the embedded view itself
        assert conn.recv(timeout=10)
