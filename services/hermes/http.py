"""Hermes' HTTP routes (everything on its port that is not a WebSocket) and a strict parser of POST requests.

GET routes: ``/`` and ``/static/*`` (the monitor page), ``/healthz``, and, with a monitor token,
``/metrics``, ``/v1/intersections`` and ``/v1/control``.  POST ``/v1/control`` (operator token) sets an
intersection's control-side info.  websockets' HTTP parser refuses a request with a body, so the server
hands every non-GET request to :func:`parse_request` here.

Every problem with a request is an answer, never a dropped connection or a 500: a malformed request line
or header, a header given twice where it must be unique (Content-Length, Authorization, Host), a
Content-Length that is not plain digits, a GET with a body, or a body that is not JSON (deeply nested
included) is 400; a head over 16 KiB is 431 and a body over 64 KiB is 413, whatever the reads that brought
them.  GET heads go through the same parser (:func:`check_get_head`) before websockets reads them.
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.datastructures import Headers, MultipleValuesError
from websockets.http11 import Response

from services.hermes.auth import TokenTable
from services.hermes.hub import ControlError, Hub

__all__ = [
    "MAX_HTTP_BODY",
    "MAX_HTTP_HEAD",
    "HermesHttp",
    "HttpError",
    "HttpRequest",
    "bearer_token",
    "http_response",
    "json_response",
    "parse_request",
]

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
MAX_HTTP_HEAD = 16 * 1024
MAX_HTTP_BODY = 64 * 1024
#: headers a request may carry at most once
UNIQUE_HEADERS = ("Content-Length", "Authorization", "Host", "Content-Type")
_TOKEN = re.compile(r"[!#$%&'*+\-.^_`|~0-9A-Za-z]+")
_DIGITS = re.compile(r"[0-9]{1,9}")
_CSP = (
    "default-src 'self'; connect-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
    "frame-ancestors 'none'"
)


class HttpError(Exception):
    """A request Hermes answers with an error status (the peer's fault)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def http_response(status: int, body: bytes, content_type: str, extra: Mapping[str, str] | None = None) -> Response:
    headers = Headers()
    headers["Content-Type"] = content_type
    headers["Content-Length"] = str(len(body))
    headers["Cache-Control"] = "no-store"
    headers["X-Content-Type-Options"] = "nosniff"
    headers["Connection"] = "close"
    for k, v in (extra or {}).items():
        headers[k] = v
    return Response(status, HTTPStatus(status).phrase, headers, body)


def json_response(status: int, doc: Any) -> Response:
    return http_response(status, json.dumps(doc).encode(), "application/json")


def error_response(exc: HttpError) -> Response:
    return json_response(exc.status, {"error": exc.message})


def bearer_token(headers: Headers, query: Mapping[str, list[str]]) -> str | None:
    """The request's token: ``Authorization: Bearer T``, else ``?token=T``.  Two Authorization headers are 400."""
    try:
        auth = headers.get("Authorization")
    except MultipleValuesError:
        raise HttpError(400, "Authorization given more than once") from None
    if auth:
        scheme, _, value = str(auth).partition(" ")
        if scheme.lower() == "bearer":
            return value.strip()
        return None
    vals = query.get("token")
    return vals[0] if vals else None


@dataclass(frozen=True)
class HttpRequest:
    method: str
    target: str
    headers: Headers
    body: bytes


def parse_request(
    buf: bytes | bytearray, *, max_head: int = MAX_HTTP_HEAD, max_body: int = MAX_HTTP_BODY
) -> HttpRequest | None:
    """The request in ``buf`` once it is complete, None while more bytes are needed; HttpError if it is bad."""
    head_end = buf.find(b"\r\n\r\n", 0, max_head + 4)
    if head_end < 0:
        if len(buf) > max_head:
            raise HttpError(431, "request head too large")
        return None
    try:
        lines = bytes(buf[:head_end]).decode("ascii").split("\r\n")
    except UnicodeDecodeError:
        raise HttpError(400, "request head is not ASCII") from None
    parts = lines[0].split(" ")
    if len(parts) != 3 or not _TOKEN.fullmatch(parts[0]) or parts[2] not in ("HTTP/1.1", "HTTP/1.0"):
        raise HttpError(400, "malformed request line")
    method, target, _ = parts
    headers = Headers()
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if not sep or not _TOKEN.fullmatch(name):
            raise HttpError(400, "malformed header line")
        headers[name] = value.strip(" \t")
    for name in UNIQUE_HEADERS:
        if len(headers.get_all(name)) > 1:
            raise HttpError(400, f"{name} given more than once")
    if "Transfer-Encoding" in headers:
        raise HttpError(411, "send a Content-Length, not a transfer coding")
    text = headers.get("Content-Length", "0")
    if not _DIGITS.fullmatch(text):
        raise HttpError(400, "bad Content-Length")
    length = int(text)
    if length > max_body:
        raise HttpError(413, "request body too large")
    body = buf[head_end + 4 :]
    if len(body) < length:
        return None
    return HttpRequest(method, target, headers, bytes(body[:length]))


def check_get_head(head: bytes | bytearray) -> None:
    """Check a GET request's head (through its blank line) as strictly as :func:`parse_request` checks a
    POST's, before websockets parses it (websockets drops a request it cannot parse without an answer).
    A GET has no body: a Content-Length other than 0 is 400 (413 over the body limit, 411 for a transfer
    coding, as for a POST)."""
    if parse_request(head) is None:  # parse_request waits for more only when the head announces a body
        raise HttpError(400, "a GET request has no body")


class HermesHttp:
    """The HTTP side of one Hermes server: GET routes other than the WebSocket ones, and POST."""

    def __init__(
        self,
        hub: Hub,
        tokens: TokenTable,
        *,
        rate: float,
        intersections: list[Any],
        metrics_text: Callable[[], bytes],
        last_tick: Callable[[], float],
        started: float,
        cluster_info: Callable[[], dict[str, Any] | None] | None = None,
    ) -> None:
        self.hub = hub
        self.cluster_info = cluster_info  # a site of a cluster: its part in it (cut off: not ok)
        self.tokens = tokens
        self.rate = rate
        self.intersections = intersections
        self.metrics_text = metrics_text
        self.last_tick = last_tick
        self.started = started
        self.static = (
            {p.name: p for p in STATIC_DIR.iterdir() if p.suffix in STATIC_TYPES} if STATIC_DIR.is_dir() else {}
        )

    def get(self, path: str, headers: Headers, query: Mapping[str, list[str]]) -> Response:
        try:
            return self._get(path, headers, query)
        except HttpError as exc:
            return error_response(exc)

    def _get(self, path: str, headers: Headers, query: Mapping[str, list[str]]) -> Response:
        if path == "/healthz":
            return self._healthz(self.tokens.allows_monitor(bearer_token(headers, query)))
        if path == "/" or path == "/index.html":
            return self._static_file("index.html")
        if path == "/favicon.ico":
            return http_response(204, b"", "text/plain")
        if path.startswith("/static/"):
            return self._static_file(path[len("/static/") :])
        if path in ("/metrics", "/v1/intersections", "/v1/control"):
            if not self.tokens.allows_monitor(bearer_token(headers, query)):
                return json_response(401, {"error": "bad or missing token"})
            if path == "/metrics":
                return http_response(200, self.metrics_text(), "text/plain; version=0.0.4; charset=utf-8")
            if path == "/v1/intersections":
                return json_response(200, {"intersections": [intersection_json(i) for i in self.intersections]})
            return json_response(200, {"controls": [self.hub.control_of(n) for n in sorted(self.hub.controls)]})
        return json_response(404, {"error": f"no such path {path}"})

    def post(self, request: HttpRequest) -> Response:
        try:
            return self._post(request)
        except HttpError as exc:
            return error_response(exc)

    def _post(self, request: HttpRequest) -> Response:
        parts = urlsplit(request.target)
        if request.method != "POST":
            return json_response(405, {"error": f"{request.method} not allowed"})
        if parts.path != "/v1/control":
            return json_response(404, {"error": f"no such path {parts.path}"})
        if not self.tokens.allows_operator(bearer_token(request.headers, parse_qs(parts.query))):
            return json_response(401, {"error": "operator token required"})
        try:
            doc = json.loads(request.body.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            return json_response(400, {"error": f"bad JSON: {exc}"})
        except RecursionError:
            return json_response(400, {"error": "bad JSON: nested too deeply"})
        try:
            result = self.hub.set_control(doc)
        except ControlError as exc:
            return json_response(400, {"error": str(exc)})
        return json_response(200, result)

    def _healthz(self, full: bool) -> Response:
        """ok/not ok for anyone; the groups and vehicles only with a monitor token (or an open Hermes)."""
        now = time.monotonic()
        age = now - (self.last_tick() or self.started)
        ok = age < 5.0 / self.rate + 1.0
        cluster = self.cluster_info() if self.cluster_info is not None else None
        if cluster is not None and cluster.get("cutOff"):
            ok = False
        doc: dict[str, Any] = {"ok": ok}
        if cluster is not None:
            doc["cluster"] = cluster if full else {"cutOff": bool(cluster.get("cutOff"))}
        if full:
            doc.update(
                serverEpoch=self.hub.server_epoch,
                globalSequence=self.hub.global_sequence,
                uptimeSeconds=round(now - self.started, 3),
                **self.hub.snapshot(),
            )
        return json_response(200 if ok else 503, doc)

    def _static_file(self, name: str) -> Response:
        p = self.static.get(name)
        if p is None:
            return json_response(404, {"error": "no such file"})
        return http_response(200, p.read_bytes(), STATIC_TYPES[p.suffix], {"Content-Security-Policy": _CSP})


def intersection_json(inter: Any) -> dict[str, Any]:
    """An intersection as the monitor page draws it (ENU metres around the centre)."""
    return {
        "name": inter.name,
        "centre": {"lat": inter.centre.lat, "lon": inter.centre.lon, "alt": inter.centre.alt},
        "cooperationZoneRadius": inter.r_cz,
        "conflictArea": [[round(float(e), 3), round(float(n), 3)] for e, n in inter.conflict_area],
        "paths": {
            name: {
                "points": [[round(float(e), 3), round(float(n), 3)] for e, n in p.points],
                "caEntry": None if math.isnan(p.ca_entry) else round(p.ca_entry, 3),
                "caExit": None if math.isnan(p.ca_exit) else round(p.ca_exit, 3),
            }
            for name, p in inter.paths.items()
        },
    }
