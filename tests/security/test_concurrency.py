"""High/medium findings: ~80 concurrent requests deadlocked the DB pool (40 × 500 after
30 s); 40 simultaneous wrong passwords gave 38 × 401 + 2 × 429; the limiter lived in one
process's memory; argon2 sign-ins had no cap of their own."""

from __future__ import annotations

import asyncio
import collections

import _service_support as support
import httpx
import pytest
from _service_support import PASSWORD, PATIENT, LiveServer, add_users, http_login, make_settings
from fastapi.testclient import TestClient

from app.core.security import HashQueueFull, PasswordHashPool
from app.main import create_app

API = "/api/v1"
live_server = support.live_server


async def _burst(base: str, paths: list[str], headers: dict[str, str], n: int):
    limits = httpx.Limits(max_connections=n)
    async with httpx.AsyncClient(base_url=base, timeout=120, limits=limits) as c:
        return await asyncio.gather(
            *(c.get(paths[i % len(paths)], headers=headers) for i in range(n))
        )


def test_200_concurrent_mixed_reads_queue_instead_of_failing(live_server):
    h = http_login(live_server.url)
    pid = httpx.post(f"{live_server.url}{API}/patients/", json=PATIENT, headers=h).json()["id"]
    paths = [
        f"{API}/patients/{pid}",
        f"{API}/patients/",
        f"{API}/plans/",
        f"{API}/simulations/",
        f"{API}/users/me",
        f"{API}/patients/{pid}/history",
    ]
    responses = asyncio.run(_burst(live_server.url, paths, h, 200))
    codes = collections.Counter(r.status_code for r in responses)
    assert codes == {200: 200}, codes
    assert live_server.app.state.engine.pool.checkedout() == 0  # every connection returned


async def _wrong_logins(base: str, n: int, username: str = "alice"):
    async with httpx.AsyncClient(base_url=base, timeout=120) as c:
        body = {"username": username, "password": "definitely wrong"}
        return await asyncio.gather(*(c.post(f"{API}/login", json=body) for _ in range(n)))


def test_40_simultaneous_wrong_passwords_give_exactly_max_attempts_401(tmp_path):
    with LiveServer(make_settings(tmp_path, login_max_attempts=5)) as server:
        add_users(server.app)
        responses = asyncio.run(_wrong_logins(server.url, 40))
        codes = collections.Counter(r.status_code for r in responses)
        assert codes == {401: 5, 429: 35}, codes
        # the right password is refused too while the window lasts
        r = httpx.post(f"{server.url}{API}/login", json={"username": "alice", "password": PASSWORD})
        assert r.status_code == 429 and int(r.headers["retry-after"]) > 0


def test_limit_survives_a_restart_and_is_shared_by_two_apps(tmp_path):
    settings = make_settings(tmp_path, login_max_attempts=3)
    first = create_app(settings)
    with TestClient(first) as a:
        add_users(first)
        for _ in range(3):
            assert (
                a.post(
                    f"{API}/login", json={"username": "bob", "password": "nope nope"}
                ).status_code
                == 401
            )
    second = create_app(settings)  # a restart, or a second worker on the same database
    with TestClient(second) as b:
        r = b.post(f"{API}/login", json={"username": "bob", "password": PASSWORD})
        assert r.status_code == 429


def test_failed_unknown_username_is_not_stored_verbatim(tmp_path):
    app = create_app(make_settings(tmp_path))
    with TestClient(app) as c:
        add_users(app)
        typed = "MySecretPassw0rd!"  # typed into the username field by mistake
        c.post(f"{API}/login", json={"username": typed, "password": "x"})
        h = support.login_headers(c)
        entries = c.get(f"{API}/utils/audit", headers=h).json()
        failed = [e for e in entries if e["action"] == "login.failed"]
        assert failed and all(typed not in (e["username"] + (e["detail"] or "")) for e in failed)
        assert failed[0]["username"].startswith("unknown:")


def test_hash_pool_has_a_bounded_queue():
    pool = PasswordHashPool(workers=1, queue_max=2)

    async def main():
        from app.core.security import hash_password

        h = hash_password("some password here")
        return await asyncio.gather(
            *(pool.verify("some password here", h) for _ in range(8)), return_exceptions=True
        )

    try:
        results = asyncio.run(main())
    finally:
        pool.close()
    assert sum(r is True for r in results) == 3  # 1 running + 2 queued
    assert sum(isinstance(r, HashQueueFull) for r in results) == 5


@pytest.mark.parametrize("n", [60])
def test_sign_in_burst_does_not_starve_cheap_reads(tmp_path, n):
    with LiveServer(make_settings(tmp_path)) as server:
        add_users(server.app)
        h = http_login(server.url, "bob")

        async def main():
            async with httpx.AsyncClient(base_url=server.url, timeout=120) as c:
                body = {"username": "alice", "password": "wrong but long"}
                logins = [asyncio.create_task(c.post(f"{API}/login", json=body)) for _ in range(n)]
                await asyncio.sleep(0.05)
                read = await c.get(f"{API}/utils/limits", headers=h)
                done = await asyncio.gather(*logins)
                return read, done

        read, done = asyncio.run(main())
        assert read.status_code == 200
        assert all(r.status_code in (401, 429, 503) for r in done)
        assert not any(r.status_code >= 500 and r.status_code != 503 for r in done)
