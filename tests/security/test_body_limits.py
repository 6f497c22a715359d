"""High finding: no body-size limit, bodies parsed before sign-in. The request guard answers
413 before one byte of an over-long body is parsed, JSON and uploads with separate caps."""

from __future__ import annotations

import _service_support as support
import httpx
from _service_support import PASSWORD

client, auth, settings = support.client, support.auth, support.settings
live_server = support.live_server
API = "/api/v1"


def test_declared_oversized_json_is_413_before_sign_in(client, settings):
    limit = settings.max_json_body_bytes
    body = b'{"username": "' + b"a" * (limit + 10) + b'", "password": "x"}'
    r = client.post(f"{API}/patients/", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 413  # not 401: the body never reached parsing or sign-in
    assert str(limit) in r.json()["detail"]


def test_streamed_json_without_length_is_cut_at_the_limit(client, settings):
    limit = settings.max_json_body_bytes

    def chunks():
        for _ in range(limit // 65536 + 4):
            yield b" " * 65536

    r = client.post(f"{API}/login", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text


def test_uploads_have_their_own_larger_cap(client, settings, auth):
    files = {"file": ("big.mcap", b"\0" * (settings.max_json_body_bytes * 2))}
    data = {"patient_id": "x"}
    r = client.post(f"{API}/mirror/replay", files=files, data=data, headers=auth)
    assert r.status_code != 413  # 2 MB is fine for an upload, not for JSON
    big = {"file": ("big.mcap", b"\0" * (settings.max_upload_body_bytes + 1))}
    r = client.post(f"{API}/mirror/replay", files=big, data=data, headers=auth)
    assert r.status_code == 413 and "upload" in r.json()["detail"]


def test_streamed_upload_over_the_cap_is_413(live_server):
    limit = live_server.app.state.settings.max_upload_body_bytes
    boundary = "xyz"

    def body():
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.mcap"'
            "\r\nContent-Type: application/octet-stream\r\n\r\n"
        ).encode()
        for _ in range(limit // 1_000_000 + 3):
            yield b"\0" * 1_000_000
        yield f"\r\n--{boundary}--\r\n".encode()

    r = httpx.post(
        f"{live_server.url}{API}/mirror/replay",
        content=body(),
        headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
        timeout=60,
    )
    assert r.status_code == 413, r.text


def test_normal_sign_in_still_works(client):
    r = client.post(f"{API}/login", json={"username": "alice", "password": PASSWORD})
    assert r.status_code == 200
