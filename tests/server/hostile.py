"""Hostile HTTP clients over real sockets, for the tests and benchmarks of a live server.

:func:`raw_request` sends one request on a socket of its own, and reads the answer as soon as
one comes, even before the body is sent (so a refusal by the headers alone shows). The
:class:`HostileClients` run together, each in a thread, until stopped: large bodies (11, 3.5
and 1.15 MB, logged in and not), bodies of 70 000 keys (0.9 MB), nested 950 and 100 000 levels deep,
NaN and lone surrogates, a chunked body that never ends, slow senders (a byte every 0.2 s of
the headers or of the body), and hundreds of connections left open. Every answer's status is
counted; :class:`AgeSampler` samples the server's heartbeat age from the shared memory.

``cpus``: the CPUs the clients run on. A remote client takes no CPU from the server; on one
machine the tests put them on the controller's CPU (``controller_cpu``: the server keeps off
it, the controller's SCHED_FIFO thread pre-empts them), so that what is measured is what the
server does with the requests, not the clients' own CPU taken from the server's core.

:func:`malformed_bodies` makes, from the OpenAPI document, every operation's example body
with one value at a time made NaN, Infinity, 1e999, a lone surrogate or an array nested 500
and 950 levels deep; each must get a 422 naming the field (test_schemathesis.py in-process,
``python -m tests.server.hostile BASE TOKEN`` in schemathesis_live.sh against a live server).
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import re
import select
import socket
import statistics
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from typing import Any

__all__ = [
    "AgeSampler",
    "HostileClients",
    "check_malformed",
    "controller_cpu",
    "main",
    "malformed_bodies",
    "many_keys",
    "nested",
    "raw_request",
]


_NAN_PROTOCOL = b'{"name": "x", "blocks": [{"kind": "rest", "duration_s": NaN}]}'


def controller_cpu() -> set[int]:
    """The CPU the controller pins itself to (the last allowed one, controller/rt/pacing.py)."""
    return {max(os.sched_getaffinity(0))}


def many_keys(n: int) -> bytes:
    """A JSON object of ``n`` distinct keys (90 000 keys: 1.15 MB, 70 000: 0.9 MB)."""
    return json.dumps({f"k{i}": 0 for i in range(n)}).encode()


def nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


def _head(method: str, path: str, headers: dict[str, str]) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _status(sock: socket.socket, timeout_s: float) -> int:
    """The status code of the answer on ``sock`` (0 if none came within ``timeout_s``)."""
    sock.settimeout(timeout_s)
    data = b""
    with contextlib.suppress(OSError):
        while b"\r\n" not in data:
            chunk = sock.recv(4096)
            if not chunk:
                break
            data += chunk
    try:
        return int(data.split(b" ", 2)[1])
    except (IndexError, ValueError):
        return 0


def raw_request(
    port: int,
    path: str,
    body: bytes,
    *,
    token: str | None = None,
    content_type: str = "application/json",
    early_s: float = 0.3,
    timeout_s: float = 30.0,
) -> tuple[int, float, bool]:
    """POST ``body`` to ``path`` on a new connection: the status (0: none, or the connection
    was reset before one came), the seconds to it, and whether it came before the body was
    sent (the server waited ``early_s`` for nothing more than the headers)."""
    headers = {"Content-Type": content_type, "Content-Length": str(len(body))}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    t0 = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        sock.sendall(_head("POST", path, headers))
        early = bool(select.select([sock], [], [], early_s)[0])
        if not early:
            with contextlib.suppress(OSError):  # the server may answer and close mid-body
                sock.sendall(body)
        status = _status(sock, timeout_s)
    return status, time.perf_counter() - t0, early


class AgeSampler(threading.Thread):
    """The age of the server's heartbeat (shared memory), every 2 ms, until stopped."""

    def __init__(self, client: object) -> None:
        super().__init__(daemon=True)
        self.client = client
        self.ages_s: list[float] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(0.002):
            age = self.client.server_heartbeat_age_s()  # type: ignore[attr-defined]
            if age != float("inf"):
                self.ages_s.append(age)

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)

    def summary_ms(self) -> tuple[float, float, float]:
        """(median, 99th percentile, maximum) of the ages, ms."""
        ages = sorted(self.ages_s)
        if not ages:
            return (float("nan"),) * 3
        p99 = ages[min(len(ages) - 1, int(0.99 * len(ages)))]
        return 1e3 * statistics.median(ages), 1e3 * p99, 1e3 * ages[-1]


class HostileClients:
    """The hostile clients of the module docstring against ``port`` (``token``: a valid bearer
    token, for the logged-in cases). ``statuses`` counts the answers by case and status."""

    def __init__(
        self,
        port: int,
        token: str,
        *,
        connections: int = 300,
        pause_s: float = 0.02,
        cpus: set[int] | None = None,
    ) -> None:
        self.port = port
        self.cpus = cpus
        self.pause_s = pause_s
        self.token = token
        self.connections = connections
        self.statuses: collections.Counter[tuple[str, int]] = collections.Counter()
        self.times_s: dict[str, list[float]] = collections.defaultdict(list)
        self._halt = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        keys = many_keys(90_000)
        self.cases: list[tuple[str, str, bytes, bool]] = [
            # (name, path, body, logged in)
            ("11MB anonymous", "/api/v1/patients", b"[" + b"0," * 5_500_000 + b"0]", False),
            ("3.4MB anonymous", "/api/v1/patients", many_keys(260_000), False),
            ("1.15MB keys anonymous", "/api/v1/patients", keys, False),
            ("1.15MB keys", "/api/v1/patients", keys, True),
            ("0.9MB keys", "/api/v1/protocols", many_keys(70_000), True),
            ("0.9MB empty arrays", "/api/v1/protocols", b"[" + b"[]," * 300_000 + b"[]]", True),
            ("nested 950", "/api/v1/protocols", nested(950), True),
            ("nested 100k", "/api/v1/protocols", nested(100_000), True),
            ("NaN", "/api/v1/protocols", _NAN_PROTOCOL, True),
            ("surrogate", "/api/v1/patients", b'{"code": "\\ud800"}', True),
            ("login keys", "/api/v1/auth/login", many_keys(70_000), False),
        ]

    # ---- the clients ---------------------------------------------------------------------
    def _count(self, case: str, status: int, elapsed_s: float) -> None:
        with self._lock:
            self.statuses[(case, status)] += 1
            self.times_s[case].append(elapsed_s)

    def _bodies(self) -> None:
        while not self._halt.is_set():
            for name, path, body, logged_in in self.cases:
                if self._halt.is_set():
                    return
                try:
                    status, elapsed, _ = raw_request(
                        self.port, path, body, token=self.token if logged_in else None
                    )
                except OSError:
                    status, elapsed = 0, 0.0
                self._count(name, status, elapsed)
                # Paced (50 requests/s per client): the point is what the server does with a
                # body, not a flood of connections on a 2-core VM shared with the server.
                self._halt.wait(self.pause_s)

    def _chunked(self) -> None:
        """A chunked body of 64 kB chunks that would never end."""
        chunk = b"%x\r\n%s\r\n" % (65536, b" " * 65536)
        headers = {"Authorization": f"Bearer {self.token}", "Content-Type": "application/json",
                   "Transfer-Encoding": "chunked"}  # fmt: skip
        while not self._halt.is_set():
            t0 = time.perf_counter()
            with socket.create_connection(("127.0.0.1", self.port), timeout=10) as sock:
                sock.sendall(_head("POST", "/api/v1/protocols", headers))
                with contextlib.suppress(OSError):
                    for _ in range(1000):  # 64 MB at most
                        if select.select([sock], [], [], 0)[0]:
                            break
                        sock.sendall(chunk)
                self._count("chunked endless", _status(sock, 10.0), time.perf_counter() - t0)
            self._halt.wait(self.pause_s)

    def _slow(self, body: bool) -> None:
        """One request sent a byte every 0.2 s: its headers, or (``body``) its body."""
        payload = json.dumps({"name": "slow"}).encode() * 20
        headers = {"Authorization": f"Bearer {self.token}", "Content-Type": "application/json",
                   "Content-Length": str(len(payload))}  # fmt: skip
        head = _head("POST", "/api/v1/protocols", headers)
        data = head + payload if body else head
        while not self._halt.is_set():
            with (
                contextlib.suppress(OSError),
                socket.create_connection(("127.0.0.1", self.port), timeout=10) as sock,
            ):
                if body:
                    sock.sendall(head)
                    data = payload
                for i in range(len(data)):
                    if self._halt.wait(0.2):
                        return
                    sock.sendall(data[i : i + 1])
                self._count("slow body" if body else "slow headers", _status(sock, 10), 0)

    def _idle(self) -> None:
        """Hundreds of connections opened and left open (half of them mid-headers)."""
        socks = []
        try:
            for i in range(self.connections):
                if self._halt.is_set():
                    break
                with contextlib.suppress(OSError):
                    s = socket.create_connection(("127.0.0.1", self.port), timeout=5)
                    if i % 2:
                        s.sendall(b"POST /api/v1/protocols HTTP/1.1\r\nHost: x\r\n")
                    socks.append(s)
            self._count("idle connections", len(socks), 0)
            self._halt.wait()
        finally:
            for s in socks:
                s.close()

    # ---- lifetime ------------------------------------------------------------------------
    def _run(self, target: Callable[..., None], *args: object) -> None:
        if self.cpus:
            os.sched_setaffinity(0, self.cpus)  # this thread only (Linux)
        target(*args)

    def start(self) -> HostileClients:
        targets: Iterable[tuple[Callable[..., None], tuple[object, ...]]] = [
            (self._idle, ()), (self._bodies, ()), (self._bodies, ()), (self._chunked, ()),
            (self._slow, (False,)), (self._slow, (True,)),
        ]  # fmt: skip
        for target, args in targets:
            t = threading.Thread(target=self._run, args=(target, *args), daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._halt.set()
        for t in self._threads:
            t.join(40.0)

    def server_errors(self) -> list[tuple[str, int]]:
        """The cases answered 5xx (case, status)."""
        return [key for key in self.statuses if key[1] >= 500]


# ---- malformed bodies for every operation of the OpenAPI document (issue 13, item 6) --------

#: Number literals Python's parser takes and JSON does not, and text that is not characters.
BAD_NUMBERS = ("NaN", "Infinity", "-Infinity", "1e999", "-1e999")
BAD_TEXTS = ('"\\ud800"', '"a\\udfff"', '"\\ud83d"', b'"\xed\xa0\x80"')  # the last as raw UTF-8
DEPTHS = (500, 950)
_MARK = "\u2603hostile\u2603"


def _example(doc: dict[str, Any], schema: dict[str, Any]) -> Any:
    ref = schema.get("$ref")
    if ref:
        schema = doc["components"]["schemas"][ref.rsplit("/", 1)[1]]
    examples = schema.get("examples") or [{}]
    return examples[0]


def _leaf_paths(value: Any, path: tuple[str | int, ...] = ()) -> Iterator[tuple[str | int, ...]]:
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _leaf_paths(v, (*path, k))
    elif isinstance(value, list) and value:
        yield from _leaf_paths(value[0], (*path, 0))
    elif path:
        yield path


def _with(value: Any, path: tuple[str | int, ...], new: Any) -> Any:
    """``value`` with the value at ``path`` (a key that may be new) replaced by ``new``."""
    if not path:
        return new
    copy: Any = dict(value) if isinstance(value, dict) else list(value)
    copy[path[0]] = new if len(path) == 1 else _with(copy[path[0]], path[1:], new)
    return copy


def malformed_bodies(
    doc: dict[str, Any], known: dict[str, str]
) -> Iterator[tuple[str, str, bytes, str | None]]:
    """``(method, path, body, field)`` for every operation with a JSON body: its example with
    one value at a time (and a key added) replaced by NaN, Infinity, 1e999, a lone surrogate
    or an array nested 500 and 950 levels deep. ``field``: the dotted path the 422 must name
    (None for the nesting, refused wherever the schema first finds it wrong). Path parameters
    are taken from ``known`` (else a random UUID)."""
    for route, operations in doc["paths"].items():
        for method, op in operations.items():
            content = (op.get("requestBody") or {}).get("content", {})
            if "application/json" not in content:
                continue
            path = route
            for name in re.findall(r"{(\w+)}", route):
                path = path.replace("{" + name + "}", known.get(name, str(uuid.uuid4())))
            example = _example(doc, content["application/json"]["schema"])
            if not isinstance(example, dict):
                continue
            leaves = [*_leaf_paths(example), ("zz_hostile",)]
            for leaf in leaves:
                body = json.dumps(_with(example, leaf, _MARK))
                field = ".".join(map(str, ("body", *leaf)))
                for raw in (*BAD_NUMBERS, *BAD_TEXTS):
                    yield method.upper(), path, _mark(body, raw), field
                for depth in DEPTHS:
                    yield method.upper(), path, _mark(body, "[" * depth + "]" * depth), None


def _mark(body: str, raw: str | bytes) -> bytes:
    """``body`` (JSON text) with the marked value replaced by ``raw`` (bytes: as they are)."""
    raw_bytes = raw if isinstance(raw, bytes) else raw.encode()
    return raw_bytes.join(part.encode() for part in body.split(json.dumps(_MARK)))


def check_malformed(answer: int, detail: Any, field: str | None) -> str | None:
    """What is wrong with the answer to a malformed body (None: a 422 at ``field``)."""
    if answer != 422:
        return f"answered {answer}"
    fields = [item.get("field") for item in detail] if isinstance(detail, list) else []
    if not fields or None in fields:
        return f"422 without a field path: {detail!r:.300}"
    if field is not None and field not in fields:
        return f"422 at {fields} instead of {field}"
    return None


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.server.hostile BASE TOKEN``: every malformed body against the server
    at BASE (``http://127.0.0.1:8000``), as an admin's bearer TOKEN; exit 1 on any answer other
    than a 422 with the field path (tests/server/schemathesis_live.sh)."""
    import httpx

    base, token = (argv if argv is not None else sys.argv[1:])[:2]
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    with httpx.Client(base_url=base, headers=headers, timeout=30) as client:
        doc = client.get("/openapi.json").json()
        codes: collections.Counter[int] = collections.Counter()
        failures = []
        for method, path, body, field in malformed_bodies(doc, {"step_key": "low_pressure"}):
            r = client.request(method, path, content=body)
            codes[r.status_code] += 1
            detail = r.json().get("detail") if r.status_code == 422 else None
            problem = check_malformed(r.status_code, detail, field)
            if problem is not None:
                failures.append(f"{method} {path} {body[:80]!r}: {problem}")
    print(
        f"malformed bodies: {sum(codes.values())} requests, answers {dict(sorted(codes.items()))}"
    )
    for line in failures[:50]:
        print("  " + line)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
