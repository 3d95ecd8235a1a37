"""Fake servers on loopback for tests: an openpi websocket policy server and an OpenAI-compatible chat server.

Both bind 127.0.0.1 on an ephemeral port, serve from daemon threads, record what they received, and stop by
themselves after ``lifetime_s`` (or on ``stop()`` / leaving the ``with`` block). Each request consumes the next
entry of ``script`` (then falls back to ``Ok()``):

- ``Ok(content=None)``: a good answer (openpi: the policy's output; OpenAI: ``content``, or the responder's);
- ``Slow(delay_s, then=Ok())``: answer ``then`` after a delay (past the client's timeout, in tests);
- ``Fail(status=500, text=...)``: openpi: a text frame (its error) then close 1011, as openpi's server does;
  OpenAI: an HTTP error status with an OpenAI-style error body;
- ``Hangup(refuse_next=0)``: drop the connection without answering (a server dying mid-episode); the openpi fake
  then refuses the next ``refuse_next`` handshakes (down for a while, then back);
- ``RawBody(body, status=200)``: a verbatim HTTP body / binary frame, e.g. one that is not JSON / msgpack;
- ``Trickle(byte_every_s)`` (OpenAI fake): a good answer sent one byte at a time.

The openpi fake also refuses the next ``refuse_handshakes`` connection attempts with HTTP 503 (a server that is
down and comes back), checks ``Authorization: Api-Key <key>`` when given one, and answers ``GET /healthz``.
It speaks the protocol with :mod:`findjax.adapters.msgpack_numpy` unless another ``codec`` (a module with
``packb``/``unpackb``, e.g. ``openpi_client.msgpack_numpy``) is passed.
"""
from __future__ import annotations

import http.server
import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any, NamedTuple

import numpy as np

from findjax.adapters import msgpack_numpy

log = logging.getLogger(__name__)


class Ok(NamedTuple):
    content: str | None = None


class Slow(NamedTuple):
    delay_s: float
    then: Any = Ok()


class Fail(NamedTuple):
    status: int = 500
    text: str = "Traceback (most recent call last):\n  fake server error"
    headers: tuple = ()  # OpenAI fake: extra response headers, e.g. (("Retry-After", "2"),)


class Trickle(NamedTuple):
    """OpenAI fake: a good answer whose body is sent one byte every ``byte_every_s`` seconds."""

    byte_every_s: float
    content: str | None = None


class Hangup(NamedTuple):
    """Drop the connection without answering. openpi fake: then refuse the next ``refuse_next`` handshakes with
    HTTP 503 (a server that dies mid-episode and takes a while to come back); ignored by the OpenAI fake."""

    refuse_next: int = 0


class RawBody(NamedTuple):
    """Send ``body`` verbatim: the HTTP response body (OpenAI fake) or a binary frame of its UTF-8 bytes (openpi)."""

    body: str | bytes
    status: int = 200


class _Script:
    def __init__(self, script: Iterable[Any] | None):
        self._items = list(script or [])
        self._lock = threading.Lock()

    def next(self) -> Any:
        with self._lock:
            return self._items.pop(0) if self._items else Ok()

    def extend(self, items: Iterable[Any]) -> None:
        with self._lock:
            self._items.extend(items)


def droid_fake_policy(obs: Mapping[str, Any], chunk: tuple[int, int] = (15, 8)) -> dict[str, Any]:
    """A deterministic stand-in for pi0.5-DROID: ``actions[t, j] = joint_position[j] + 0.01 * t`` for the 7 joints,
    gripper column = ``gripper_position``. Echoes the prompt so tests can tell replies apart."""
    q = np.asarray(obs.get("observation/joint_position", np.zeros(7)), dtype=np.float32).reshape(-1)[:7]
    g = float(np.asarray(obs.get("observation/gripper_position", [0.0]), dtype=np.float32).reshape(-1)[0])
    horizon, dim = chunk
    actions = np.zeros((horizon, dim), dtype=np.float32)
    actions[:, :7] = q[None, :] + 0.01 * np.arange(horizon, dtype=np.float32)[:, None]
    actions[:, dim - 1] = g
    return {"actions": actions, "prompt": str(obs.get("prompt", ""))}


class _ServerThread:
    """Start/stop plumbing shared by both fakes."""

    lifetime_s: float
    _timer: threading.Timer | None = None

    def _start_lifetime(self) -> None:
        self._timer = threading.Timer(self.lifetime_s, self.stop)
        self._timer.daemon = True
        self._timer.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _shutdown(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        """Stop serving (idempotent): cancel the lifetime timer, shut the server down, join its thread."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        if self._timer is not None:
            self._timer.cancel()
        self._shutdown()
        self._thread.join(timeout=5.0)


class FakeOpenPIServer(_ServerThread):
    """An openpi-protocol websocket server. ``policy(obs_dict) -> reply dict`` (default :func:`droid_fake_policy`)."""

    def __init__(
        self,
        policy: Callable[[dict], dict] | None = None,
        *,
        metadata: Mapping[str, Any] | None = None,
        script: Iterable[Any] | None = None,
        api_key: str | None = None,
        codec: Any = msgpack_numpy,
        refuse_handshakes: int = 0,
        lifetime_s: float = 30.0,
        host: str = "127.0.0.1",
        port: int = 0,
    ):
        from websockets.sync.server import serve  # noqa: PLC0415

        self.policy = policy or droid_fake_policy
        self.metadata = dict(metadata) if metadata is not None else {"policy": "fake-pi05-droid", "chunk": [15, 8]}
        self.script = _Script(script)
        self.api_key = api_key
        self.codec = codec
        self.refuse_handshakes = int(refuse_handshakes)
        self.lifetime_s = float(lifetime_s)
        self.requests: list[dict] = []  # decoded observations, in arrival order
        self.handshake_headers: list[dict[str, str]] = []
        self.n_connections = 0
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._server = serve(self._handle, host, port, compression=None, max_size=None,
                             process_request=self._process_request, close_timeout=0.5)
        self.host = host
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="fake-openpi", daemon=True)
        self._thread.start()
        self._start_lifetime()

    @property
    def uri(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _process_request(self, connection, request):
        import http as _http  # noqa: PLC0415

        self.handshake_headers.append(dict(request.headers.raw_items()))
        if request.path == "/healthz":
            return connection.respond(_http.HTTPStatus.OK, "OK\n")
        with self._lock:
            if self.refuse_handshakes > 0:
                self.refuse_handshakes -= 1
                return connection.respond(_http.HTTPStatus.SERVICE_UNAVAILABLE, "down\n")
        if self.api_key is not None and request.headers.get("Authorization") != f"Api-Key {self.api_key}":
            return connection.respond(_http.HTTPStatus.UNAUTHORIZED, "bad api key\n")
        return None

    def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed  # noqa: PLC0415

        with self._lock:
            self.n_connections += 1
        try:
            ws.send(self.codec.packb(self.metadata))
            while not self._stopped.is_set():
                try:
                    message = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(message, str):
                    ws.send("expected a binary msgpack frame")
                    continue
                obs = self.codec.unpackb(message)
                self.requests.append(obs)
                if isinstance(obs, dict) and "__ctrl__" in obs:
                    ws.send(self.codec.packb({"__ack__": obs["__ctrl__"]}))
                    continue
                step = self.script.next()
                if isinstance(step, Slow):
                    self._stopped.wait(step.delay_s)
                    step = step.then
                if isinstance(step, Hangup):
                    with self._lock:
                        self.refuse_handshakes += int(step.refuse_next)
                    ws.socket.shutdown(socket.SHUT_RDWR)
                    ws.socket.close()
                    return
                if isinstance(step, RawBody):
                    ws.send(step.body if isinstance(step.body, bytes) else step.body.encode())
                    continue
                if isinstance(step, Fail):
                    ws.send(step.text)
                    ws.close(code=1011, reason="Internal server error. Traceback included in previous frame.")
                    return
                reply = dict(self.policy(obs))
                reply["server_timing"] = {"infer_ms": 0.0}
                ws.send(self.codec.packb(reply))
        except (ConnectionClosed, OSError):
            return

    def _shutdown(self) -> None:
        self._server.shutdown()


# --- OpenAI-compatible chat server ----------------------------------------------------------------------------


def selection_answer(names: Iterable[str], reasoning: str = "fake scene reasoning") -> str:
    """JSON content of a feasible-task answer, as the VLM is asked to write it."""
    return json.dumps({"reasoning": reasoning, "feasible_tasks": list(names)})


def judge_answer(success: bool, reason: str = "fake verdict") -> str:
    """JSON content of a success-judgement answer."""
    return json.dumps({"reason": reason, "success": bool(success)})


def _chat_completion(content: str, model: str) -> dict:
    return {
        "id": "chatcmpl-fake",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [{"index": 0, "finish_reason": "stop", "logprobs": None,
                     "message": {"role": "assistant", "content": content, "refusal": None}}],
        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
    }


class FakeOpenAIServer(_ServerThread):
    """An OpenAI-compatible ``POST /v1/chat/completions`` server.

    ``responder(body) -> content`` makes the default answer from the request's JSON body (default: a judge
    verdict ``success=True``). ``requests`` holds the JSON bodies received, ``auth_headers`` the Authorization
    header of each request (so a test can check the key reached the server).
    """

    def __init__(
        self,
        responder: Callable[[dict], str] | None = None,
        *,
        script: Iterable[Any] | None = None,
        retry_after_ms: int | None = None,
        lifetime_s: float = 30.0,
        host: str = "127.0.0.1",
        port: int = 0,
    ):
        self.responder = responder or (lambda body: judge_answer(True))
        self.script = _Script(script)
        self.retry_after_ms = retry_after_ms
        self.lifetime_s = float(lifetime_s)
        self.requests: list[dict] = []
        self.auth_headers: list[str | None] = []
        self._stopped = threading.Event()
        fake = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # keep test output quiet
                pass

            def _send_json(self, status: int, payload: dict | str, extra: Mapping[str, str] = {}) -> None:
                data = (payload if isinstance(payload, str) else json.dumps(payload)).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    for k, v in extra.items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(data)
                    self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout): fine
                    self.close_connection = True

            def do_GET(self):  # noqa: N802
                if self.path.rstrip("/").endswith("/models"):
                    self._send_json(200, {"object": "list", "data": [{"id": "fake-vlm", "object": "model"}]})
                else:
                    self._send_json(404, {"error": {"message": "not found", "type": "invalid_request_error"}})

            def do_POST(self):  # noqa: N802
                length = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(length)
                if not self.path.rstrip("/").endswith("/chat/completions"):
                    self._send_json(404, {"error": {"message": f"no route {self.path}", "type": "not_found"}})
                    return
                try:
                    body = json.loads(raw)
                except json.JSONDecodeError:
                    self._send_json(400, {"error": {"message": "body is not JSON", "type": "invalid_request_error"}})
                    return
                fake.requests.append(body)
                fake.auth_headers.append(self.headers.get("Authorization"))
                step = fake.script.next()
                if isinstance(step, Slow):
                    fake._stopped.wait(step.delay_s)
                    step = step.then
                if isinstance(step, Hangup):
                    self.close_connection = True
                    try:
                        self.connection.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                    return
                if isinstance(step, Fail):
                    extra = {"retry-after-ms": str(fake.retry_after_ms)} if fake.retry_after_ms is not None else {}
                    extra.update(dict(step.headers))
                    self._send_json(step.status, {"error": {"message": step.text, "type": "server_error",
                                                            "code": None, "param": None}}, extra)
                    return
                if isinstance(step, RawBody):
                    self._send_json(step.status, step.body if isinstance(step.body, str) else step.body.decode())
                    return
                content = step.content if step.content is not None else fake.responder(body)
                if isinstance(step, Trickle):
                    data = json.dumps(_chat_completion(content, str(body.get("model", "fake-vlm")))).encode()
                    try:
                        self.send_response(200)
                        self.send_header("Content-Type", "application/json")
                        self.send_header("Content-Length", str(len(data)))
                        self.end_headers()
                        self.wfile.flush()
                        for i in range(len(data)):
                            if fake._stopped.wait(step.byte_every_s):
                                return
                            self.wfile.write(data[i:i + 1])
                            self.wfile.flush()
                    except (BrokenPipeError, ConnectionResetError):
                        self.close_connection = True
                    return
                self._send_json(200, _chat_completion(content, str(body.get("model", "fake-vlm"))))

        class Server(http.server.ThreadingHTTPServer):
            daemon_threads = True
            allow_reuse_address = True

        self._httpd = Server((host, port), Handler)
        self.host = host
        self.port = self._httpd.server_address[1]
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="fake-openai", daemon=True)
        self._thread.start()
        self._start_lifetime()

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}/v1"

    def _shutdown(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
