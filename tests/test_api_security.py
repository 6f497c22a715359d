"""Unit checks of app/core/security.py: argon2 hashing, tokens, the sign-in rate limiter."""

from __future__ import annotations

import time

from app.core.security import (
    LoginRateLimiter,
    constant_time_equal,
    hash_password,
    hash_token,
    needs_rehash,
    new_token,
    verify_password,
)


def test_argon2_hash_and_verify():
    h = hash_password("correct horse battery")
    assert h.startswith("$argon2id$") and "m=65536" in h
    assert verify_password("correct horse battery", h)
    assert not verify_password("wrong", h)
    assert not verify_password("x", "not-a-hash")
    assert not needs_rehash(h) and needs_rehash("not-a-hash")
    assert hash_password("same") != hash_password("same")  # salted


def test_tokens():
    a, b = new_token(), new_token()
    assert a != b and len(a) >= 43
    assert len(hash_token(a)) == 64 and hash_token(a) == hash_token(a)
    assert constant_time_equal(a, a) and not constant_time_equal(a, b)


def test_rate_limiter_window_and_keys():
    limiter = LoginRateLimiter(max_attempts=2, window_seconds=0.3)
    assert limiter.retry_after("Alice", "1.2.3.4") == 0
    limiter.record_failure("alice", "1.2.3.4")
    limiter.record_failure("ALICE ", "1.2.3.4")  # usernames compare case-insensitively
    assert 0 < limiter.retry_after("alice", "1.2.3.4") <= 0.3
    assert limiter.retry_after("alice", "5.6.7.8") == 0  # per address
    assert limiter.retry_after("bob", "1.2.3.4") == 0  # per user
    time.sleep(0.35)
    assert limiter.retry_after("alice", "1.2.3.4") == 0  # the window slid past
    limiter.record_failure("alice", "1.2.3.4")
    limiter.record_failure("alice", "1.2.3.4")
    limiter.reset("alice", "1.2.3.4")
    assert limiter.retry_after("alice", "1.2.3.4") == 0


def test_guard_finds_unsafe_json_values_and_makes_echoes_safe():
    import json
    import math

    from app.core.guard import find_bad_json_value, json_safe

    assert find_bad_json_value({"a": [1, 2.5, "ok\ttab\nline"]}) is None
    assert find_bad_json_value({"a": [1, {"b": math.inf}]})[0] == ["a", 1, "b"]
    assert find_bad_json_value({"x": "nul\x00"})[0] == ["x"]
    assert "surrogate" in find_bad_json_value(["\ud800"])[1]
    assert find_bad_json_value({"k\x07": 1})[1].startswith("field name")
    echo = json_safe({"input": [math.nan, -math.inf, "\udc00"]})
    assert json.dumps(echo, allow_nan=False)  # renders: no NaN, no lone surrogate
    assert echo["input"][:2] == ["nan", "-inf"]
