"""A real local HTTP server that receives webhook deliveries, for the webhook tests.

Paths choose how it answers: ``/ok`` 200, ``/fail`` 500, ``/slow`` sleeps ``slow_s``
before answering 200, ``/redirect`` 302 to ``redirect_to``, ``/flaky`` 503 for the first
``flaky_failures`` requests and 200 after. Every request is recorded (path, headers,
body, time received), so a test can check what was sent and its signature."""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass
class Received:
    path: str
    headers: dict[str, str]
    body: bytes
    at: float

    def signed_with(self, secret: str) -> bool:
        expected = "sha256=" + hmac.new(secret.encode(), self.body, hashlib.sha256).hexdigest()
        return hmac.compare_digest(expected, self.headers.get("x-seagrass-signature", ""))


@dataclass
class Receiver:
    host: str
    port: int
    slow_s: float = 2.0
    redirect_to: str = ""
    flaky_failures: int = 1
    received: list[Received] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def url(self, path: str) -> str:
        return f"http://{self.host}:{self.port}{path}"

    def requests(self, path: str | None = None) -> list[Received]:
        with self.lock:
            return [r for r in self.received if path is None or r.path == path]

    def wait_for(self, path: str, count: int = 1, timeout_s: float = 30.0) -> list[Received]:
        deadline = time.monotonic() + timeout_s
        while len(self.requests(path)) < count:
            assert time.monotonic() < deadline, f"{path}: {len(self.requests(path))} of {count}"
            time.sleep(0.02)
        return self.requests(path)


def _handler(receiver: Receiver) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: object) -> None:
            pass  # keep test output quiet

        def do_POST(self) -> None:
            length = int(self.headers.get("content-length") or 0)
            body = self.rfile.read(length)
            with receiver.lock:
                receiver.received.append(
                    Received(
                        self.path,
                        {k.lower(): v for k, v in self.headers.items()},
                        body,
                        time.time(),
                    )
                )
                flaky_seen = sum(1 for r in receiver.received if r.path == "/flaky")
            if self.path == "/fail":
                self._answer(500, b"receiver broke")
            elif self.path == "/slow":
                time.sleep(receiver.slow_s)
                self._answer(200, b"late")
            elif self.path == "/redirect":
                self.send_response(302)
                self.send_header("Location", receiver.redirect_to)
                self.send_header("Content-Length", "0")
                self.end_headers()
            elif self.path == "/flaky" and flaky_seen <= receiver.flaky_failures:
                self._answer(503, b"try later")
            else:
                self._answer(200, b"thanks " + b"x" * 5000)

        def _answer(self, status: int, body: bytes) -> None:
            self.send_response(status)
            self.send_header("Content-Type", "text/plain")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            with contextlib.suppress(OSError):  # the client gave up (a timeout test)
                self.wfile.write(body)

    return Handler


@contextmanager
def running_receiver(
    host: str = "127.0.0.1", *, slow_s: float = 2.0, redirect_to: str = "", flaky_failures: int = 1
) -> Iterator[Receiver]:
    server = ThreadingHTTPServer((host, 0), BaseHTTPRequestHandler)
    receiver = Receiver(host, int(server.server_address[1]), slow_s, redirect_to, flaky_failures)
    server.RequestHandlerClass = _handler(receiver)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, name="webhook-receiver", daemon=True)
    thread.start()
    try:
        yield receiver
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
