"""Medium finding: password change needed no current password and left other sessions
alive; no deactivate/revoke/reset; "password" and 8 spaces accepted. Also issue 16's two
mutations: the inactive-user check in the session dependency, and a password change that
PATCH /users/me ignores."""

from __future__ import annotations

import sys

import _service_support as support
import pytest
from _service_support import PASSWORD, login_headers
from sqlmodel import Session, select

from app.cli import main
from app.models import User

client, auth, settings = support.client, support.auth, support.settings
API = "/api/v1"
NEW = "violet tundra kettle 42"


def _login(client, username, password):
    return client.post(f"{API}/login", json={"username": username, "password": password})


def test_inactive_user_token_is_refused(client):
    bob = login_headers(client, "bob")
    assert client.get(f"{API}/users/me", headers=bob).status_code == 200
    with Session(client.app.state.engine) as session:  # deactivated, sessions NOT deleted
        user = session.exec(select(User).where(User.username == "bob")).one()
        user.is_active = False
        session.add(user)
        session.commit()
    refused = client.get(f"{API}/users/me", headers=bob)
    assert refused.status_code == 401 and refused.json()["detail"] == "User inactive"


def test_password_change_needs_current_and_revokes_other_sessions(client):
    first = login_headers(client, "bob")
    second = login_headers(client, "bob")
    r = client.patch(f"{API}/users/me", json={"password": NEW}, headers=first)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "current_password"]
    r = client.patch(
        f"{API}/users/me", json={"password": NEW, "current_password": "wrong one"}, headers=first
    )
    assert r.status_code == 422
    r = client.patch(
        f"{API}/users/me", json={"password": NEW, "current_password": PASSWORD}, headers=first
    )
    assert r.status_code == 200 and r.json()["password_changed_at"]
    assert client.get(f"{API}/users/me", headers=first).status_code == 200  # this one stays
    assert client.get(f"{API}/users/me", headers=second).status_code == 401  # others revoked
    assert _login(client, "bob", PASSWORD).status_code == 401  # the change took effect
    assert _login(client, "bob", NEW).status_code == 200


@pytest.mark.parametrize("weak", ["password", "        ", "short1", "qwertyuiop", "bobbobbob1"])
def test_password_policy_rejects_common_short_and_space_only(client, auth, weak):
    r = client.post(f"{API}/users/", json={"username": "dave", "password": weak}, headers=auth)
    assert r.status_code == 422 and "password" in r.json()["detail"][0]["loc"]
    bob = login_headers(client, "bob")
    r = client.patch(
        f"{API}/users/me", json={"password": weak, "current_password": PASSWORD}, headers=bob
    )
    assert r.status_code == 422


def test_admin_reset_deactivate_revoke_and_session_listing(client, auth):
    bob = login_headers(client, "bob")
    login_headers(client, "bob")
    users = client.get(f"{API}/users/", headers=auth).json()["data"]
    bob_id = next(u["id"] for u in users if u["username"] == "bob")
    sessions = client.get(f"{API}/users/{bob_id}/sessions", headers=auth).json()
    assert len(sessions) == 2 and "token" not in sessions[0]
    mine = client.get(f"{API}/users/me/sessions", headers=bob).json()
    assert sum(s["current"] for s in mine) == 1
    assert client.get(f"{API}/users/{bob_id}/sessions", headers=bob).status_code == 403
    r = client.delete(f"{API}/users/{bob_id}/sessions", headers=auth)
    assert r.status_code == 200 and client.get(f"{API}/users/me", headers=bob).status_code == 401
    r = client.post(f"{API}/users/{bob_id}/password", json={"new_password": NEW}, headers=auth)
    assert r.status_code == 200 and _login(client, "bob", NEW).status_code == 200
    bob = {"Authorization": "Bearer " + _login(client, "bob", NEW).json()["access_token"]}
    r = client.patch(f"{API}/users/{bob_id}", json={"is_active": False}, headers=auth)
    assert r.status_code == 200 and r.json()["is_active"] is False
    assert client.get(f"{API}/users/me", headers=bob).status_code == 401
    assert _login(client, "bob", NEW).status_code == 401
    r = client.patch(
        f"{API}/users/{bob_id}", json={"role": "readonly", "is_active": True}, headers=auth
    )
    assert r.status_code == 200 and r.json()["role"] == "readonly"
    actions = {e["action"] for e in client.get(f"{API}/utils/audit", headers=auth).json()}
    assert {"user.password_reset", "user.deactivate", "user.role", "session.revoke_all"} <= actions


def test_revoke_one_of_my_sessions(client):
    a = login_headers(client, "bob")
    b = login_headers(client, "bob")
    other = next(
        s for s in client.get(f"{API}/users/me/sessions", headers=b).json() if not s["current"]
    )
    assert client.delete(f"{API}/users/me/sessions/{other['id']}", headers=b).status_code == 200
    assert client.get(f"{API}/users/me", headers=a).status_code == 401
    assert client.get(f"{API}/users/me", headers=b).status_code == 200


class _Lines:
    def __init__(self, text: str) -> None:
        self._lines = text.splitlines(keepends=True)

    def readline(self) -> str:
        return self._lines.pop(0) if self._lines else ""


def test_cli_lifecycle(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("EXOTWIN_DATA_DIR", str(tmp_path))
    monkeypatch.setattr(sys, "stdin", _Lines(NEW + "\n"))
    assert main(["users", "add", "erin", "--role", "therapist", "--password-stdin"]) == 0
    monkeypatch.setattr(sys, "stdin", _Lines("password\n"))
    assert main(["users", "add", "frank", "--password-stdin"]) == 2  # policy
    assert "password too short" in capsys.readouterr().err
    monkeypatch.setattr(sys, "stdin", _Lines("another fine phrase 7\n"))
    assert main(["users", "passwd", "erin", "--password-stdin"]) == 0
    assert main(["users", "role", "erin", "readonly"]) == 0
    assert main(["users", "deactivate", "erin"]) == 0
    assert main(["users", "sessions", "erin"]) == 0
    assert main(["users", "revoke", "erin"]) == 0
    capsys.readouterr()
    assert main(["users", "list"]) == 0
    assert "readonly inactive" in capsys.readouterr().out
    assert main(["users", "activate", "nobody"]) == 1
    assert "no user 'nobody'" in capsys.readouterr().err
