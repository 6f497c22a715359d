"""The request guard: a pure ASGI middleware that runs before routing, parsing and sign-in.

For every HTTP request it

1. refuses cross-origin writes (``Origin`` present and not this server's ``Host``, or
   ``Sec-Fetch-Site: cross-site``) on unsafe methods with 403 — this stops login CSRF by a
   cross-origin form, which the session's CSRF token cannot (there is no session yet);
2. caps the body: ``Content-Length`` above the limit is answered 413 before one byte is
   read; a chunked body is counted while it streams and cut off at the limit. Multipart
   uploads (``multipart/form-data``) have their own, larger limit
   (``Settings.max_upload_body_bytes``); every other body ``Settings.max_json_body_bytes``;
3. checks JSON bodies (buffered, they are small) before FastAPI parses them: ``NaN``,
   ``±Infinity``, numbers that overflow a double (``1e400``), unpaired UTF-16 surrogates
   and NUL / control characters (other than tab, newline, carriage return) in any string
   are answered 422 naming the field, with a JSON-safe echo — never a 500.

Answers are JSON ``{"detail": ...}`` like FastAPI's own.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Annotated, Any
from urllib.parse import unquote

from pydantic import AfterValidator
from starlette.exceptions import HTTPException

__all__ = [
    "CONTROL_CHARS",
    "BodyTooLarge",
    "FormText",
    "RequestGuard",
    "find_bad_json_value",
    "json_safe",
    "refuse_unsafe_text",
]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

_UNSAFE = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: C0 controls except tab, newline and carriage return, DEL, and the C1 controls.
CONTROL_CHARS = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f]")
_SURROGATE = re.compile(r"[\ud800-\udfff]")


class BodyTooLarge(HTTPException):
    """Raised by the guarded ``receive`` once a streamed body passes its limit (413)."""

    def __init__(self, limit: int) -> None:
        super().__init__(
            413, f"request upload (multipart) larger than {limit} bytes (allowed ≤ {limit} bytes)"
        )
        self.limit = limit


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats and unpaired surrogates made printable (for echoes)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return _SURROGATE.sub(lambda m: f"\\u{ord(m.group()):04x}", value)
    if isinstance(value, bytes):
        return json_safe(value.decode("utf-8", "backslashreplace"))
    if isinstance(value, dict):
        return {str(json_safe(k)): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if value is None or isinstance(value, bool | int | float):
        return value
    return json_safe(str(value))


def _text_problem(text: str) -> str | None:
    if _SURROGATE.search(text):
        return "an unpaired UTF-16 surrogate (e.g. \\ud800) is not valid text"
    found = CONTROL_CHARS.search(text)
    if found:
        return (
            f"control character U+{ord(found.group()):04X} is not allowed in text "
            "(allowed: printable characters, tab, newline)"
        )
    return None


def refuse_unsafe_text(value: Any) -> Any:
    """``value`` unchanged if it is clean text, else ``ValueError`` saying what is wrong.

    The validator of multipart / form text fields (:data:`FormText`): the guard checks JSON
    bodies itself, but a ``multipart/form-data`` body is streamed past it, so each route's
    text fields refuse NUL, control characters and unpaired surrogates here — a 422 naming
    the field on every database (PostgreSQL would raise on NUL, SQLite would store it).
    """
    if isinstance(value, str):
        problem = _text_problem(value)
        if problem:
            raise ValueError(problem)
    return value


#: A form text field that refuses NUL / control characters and lone surrogates (422):
#: ``Annotated[FormText, Form(max_length=64)]``.
FormText = Annotated[str, AfterValidator(refuse_unsafe_text)]


def find_bad_json_value(value: Any, loc: tuple[Any, ...] = ()) -> tuple[list[Any], str] | None:
    """The first non-finite number or unsafe string in a parsed JSON document.

    Returns:
        ``(loc, message)`` or ``None`` when the document is clean.
    """
    if isinstance(value, float):
        if not math.isfinite(value):
            return [*loc], (
                f"{value} is not a finite number (NaN, Infinity and numbers beyond ±1.8e308 "
                "are refused)"
            )
        return None
    if isinstance(value, str):
        problem = _text_problem(value)
        return ([*loc], problem) if problem else None
    if isinstance(value, dict):
        for key, item in value.items():
            problem = _text_problem(key)
            if problem:
                return [*loc, json_safe(key)], f"field name: {problem}"
            found = find_bad_json_value(item, (*loc, key))
            if found:
                return found
    elif isinstance(value, list):
        for index, item in enumerate(value):
            found = find_bad_json_value(item, (*loc, index))
            if found:
                return found
    return None


def _header(scope: Scope, name: bytes) -> str | None:
    for key, val in scope.get("headers", []):
        if key.lower() == name:
            return val.decode("latin-1")
    return None


async def _answer(send: Send, status: int, detail: Any, headers: dict[str, str] | None = None):
    body = json.dumps({"detail": detail}, allow_nan=False).encode("utf-8")
    raw = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]
    raw += [(k.encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


def _origin_host(origin: str) -> str:
    return origin.split("://", 1)[-1].rstrip("/").lower()


class RequestGuard:
    """Pure ASGI middleware: origin check, body caps and JSON sanity (see the module doc).

    Args:
        app: the wrapped ASGI app.
        max_json_body_bytes: cap of non-multipart bodies, bytes.
        max_upload_body_bytes: cap of ``multipart/form-data`` bodies, bytes.
        on_refused: optional callback ``(scope, status, reason)`` (the app audits refusals).
    """

    def __init__(
        self,
        app: ASGIApp,
        max_json_body_bytes: int = 1_000_000,
        max_upload_body_bytes: int = 40_000_000,
        on_refused: Callable[[Scope, int, str], Awaitable[None]] | None = None,
    ) -> None:
        self.app = app
        self.max_json = int(max_json_body_bytes)
        self.max_upload = int(max_upload_body_bytes)
        self.on_refused = on_refused

    async def _refuse(self, scope: Scope, send: Send, status: int, detail: Any) -> None:
        if self.on_refused is not None:
            with contextlib.suppress(Exception):  # auditing must not break the answer
                await self.on_refused(scope, status, str(detail)[:300])
        await _answer(send, status, detail)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        method = scope.get("method", "GET").upper()
        for where, text in (
            ("path", scope.get("path", "")),
            ("query", unquote(scope.get("query_string", b"").decode("latin-1"))),
        ):
            problem = _text_problem(text)
            if problem:
                await self._refuse(
                    scope, send, 422, [{"loc": [where], "msg": problem, "type": "value_error"}]
                )
                return
        if method in _UNSAFE:
            origin = _header(scope, b"origin")
            host = (_header(scope, b"host") or "").lower()
            site = (_header(scope, b"sec-fetch-site") or "").lower()
            if (origin and origin != "null" and _origin_host(origin) != host) or (
                origin == "null" or site == "cross-site"
            ):
                await self._refuse(
                    scope,
                    send,
                    403,
                    f"cross-origin request refused (Origin {origin or '?'} is not this "
                    f"server, {host or '?'})",
                )
                return
        ctype = (_header(scope, b"content-type") or "").lower()
        multipart = ctype.startswith("multipart/form-data")
        limit = self.max_upload if multipart else self.max_json
        length = _header(scope, b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await self._refuse(scope, send, 400, "Content-Length is not a number")
                return
            if declared > limit:
                await self._refuse(scope, send, 413, self._too_large(limit, multipart))
                return
        if method not in _UNSAFE and length is None and not _header(scope, b"transfer-encoding"):
            await self.app(scope, receive, send)
            return
        if not multipart:
            await self._buffered(scope, receive, send, limit, ctype)
            return
        await self._streamed(scope, receive, send, limit)

    @staticmethod
    def _too_large(limit: int, multipart: bool) -> str:
        kind = "upload (multipart)" if multipart else "body"
        return f"request {kind} larger than {limit} bytes (allowed ≤ {limit} bytes)"

    async def _buffered(
        self, scope: Scope, receive: Receive, send: Send, limit: int, ctype: str
    ) -> None:
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await self._refuse(scope, send, 413, self._too_large(limit, False))
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if body and ("json" in ctype or not ctype):
            try:
                document = json.loads(body)
            except (ValueError, RecursionError):
                document = None  # FastAPI answers malformed JSON itself (422)
            found = find_bad_json_value(document) if document is not None else None
            if found:
                loc, msg = found
                await self._refuse(
                    scope,
                    send,
                    422,
                    [{"loc": ["body", *loc], "msg": msg, "type": "value_error.unsafe_json"}],
                )
                return
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _streamed(self, scope: Scope, receive: Receive, send: Send, limit: int) -> None:
        size = 0
        started = False
        exceeded = False

        async def counted() -> Message:
            nonlocal size, exceeded
            message = await receive()
            if message["type"] == "http.request":
                size += len(message.get("body", b""))
                if size > limit:
                    exceeded = True
                    raise BodyTooLarge(limit)
            return message

        async def watched(message: Message) -> None:
            nonlocal started
            if exceeded:
                # the framework may have turned the cut-off into its own error (400): the
                # answer is the 413, sent once the app's response is dropped
                last = message["type"] == "http.response.body" and not message.get("more_body")
                if last and not started:
                    started = True
                    await self._refuse(scope, send, 413, self._too_large(limit, True))
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counted, watched)
        except BodyTooLarge:
            if started:
                raise
            started = True
            await self._refuse(scope, send, 413, self._too_large(limit, True))
