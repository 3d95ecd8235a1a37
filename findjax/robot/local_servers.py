"""Local stand-ins for the two servers of ``findjax robot --sim`` (``--local-servers``), on 127.0.0.1.

- :class:`LocalPolicyServer`: a pi0.5 stand-in over openpi's websocket protocol (metadata frame on connect, one
  msgpack-numpy request -> one ``{"actions": (H, 8)}`` reply). Its policy is findjax's default base policy (the
  scripted expert with its imperfections, ``findjax.policy.base``) in the ``ee_pose`` convention; it reads the
  SimRobot's scene state directly (privileged: the request's images are not looked at). A chunk is the next
  ``chunk`` control steps of the expert planned from the scene at the request; the expert restarts when the prompt
  changes or the robot went home (a new episode).
- :class:`LocalVLMServer`: an OpenAI-compatible ``POST /v1/chat/completions`` endpoint whose "model" is the exact
  oracle of ``findjax.agent``: a feasible-task request is answered with ``feasibility(z)`` of the current scene
  (and that scene kept as the episode's *pre* state), a judgement request with ``judge(z_pre, z_now, task)``.

Both serve from daemon threads and stop with :meth:`close` (or leaving a ``with`` block). They stand in for real
servers so that the whole loop runs with one command; the README says how to point ``findjax robot`` at real ones.
"""
from __future__ import annotations

import http.server
import json
import logging
import re
import threading
import time
import numpy as np

from findjax.adapters import msgpack_numpy
from findjax.tasks import TASKS

log = logging.getLogger(__name__)

_BY_INSTRUCTION = {t.instruction.strip().lower(): t.id for t in TASKS}
_BY_NAME = {t.name: t.id for t in TASKS}


def _task_of(text: str) -> int | None:
    s = str(text).strip().strip('"').strip().lower()
    if s in _BY_INSTRUCTION:
        return _BY_INSTRUCTION[s]
    return _BY_NAME.get(s)


class LocalPolicyServer:
    """The default base policy behind openpi's protocol, driving ``robot`` (a SimRobot, ``ee_pose``)."""

    def __init__(self, robot, *, chunk: int = 8, seed: int = 0, host: str = "127.0.0.1", port: int = 0):
        import jax
        from websockets.sync.server import serve

        from findjax.policy.base import Imperfection, make_base_policy

        if getattr(robot, "convention", None) != "ee_pose":
            raise ValueError("LocalPolicyServer drives a SimRobot in the 'ee_pose' convention (--convention ee_pose)")
        if chunk < 1:
            raise ValueError(f"LocalPolicyServer: chunk must be >= 1, got {chunk}")
        self.robot, self.chunk = robot, int(chunk)
        reset, act = make_base_policy(Imperfection())

        def plan(st, z, key):
            def body(s, k):
                a, s = act(s, z, k)
                return s, a

            return jax.lax.scan(body, st, jax.random.split(key, self.chunk))

        self._reset, self._plan = reset, jax.jit(plan)
        self._key = jax.random.PRNGKey(seed)
        z0 = jax.numpy.asarray(robot.scene_state(), jax.numpy.float32)  # compile now, not in the first request
        self._plan(self._reset(self._key, jax.numpy.int32(0), z0), z0, self._key)
        self._state = None
        self._episode = (None, -1)  # (prompt, robot.n_home) the expert was started for
        self._lock = threading.Lock()
        self.requests = 0
        self._server = serve(self._handle, host, port, compression=None, max_size=None)
        self.host, self.port = host, self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="findjax-local-pi05", daemon=True)
        self._thread.start()

    @property
    def uri(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def infer(self, request: dict) -> dict:
        import jax
        import jax.numpy as jnp

        prompt = request.get("prompt")
        task = _task_of(prompt) if isinstance(prompt, str) else None
        if task is None:
            raise ValueError(f"unknown prompt {prompt!r}: expected one of the eight task instructions")
        with self._lock:
            z = jnp.asarray(self.robot.scene_state(), jnp.float32)
            episode = (prompt, int(getattr(self.robot, "n_home", 0)))
            self._key, k_reset, k_plan = jax.random.split(self._key, 3)
            if self._state is None or episode != self._episode:
                self._state = self._reset(k_reset, jnp.int32(task), z)
                self._episode = episode
            self._state, actions = self._plan(self._state, z, k_plan)
            self.requests += 1
        return {"actions": np.asarray(actions, np.float32)}

    def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            ws.send(msgpack_numpy.packb({"policy": "findjax-local-base-policy", "action_convention": "ee_pose",
                                         "chunk": [self.chunk, 8]}))
            for message in ws:
                if isinstance(message, str):
                    ws.send("expected a binary msgpack frame")
                    continue
                t0 = time.perf_counter()
                try:
                    reply = self.infer(msgpack_numpy.unpackb(message))
                except Exception as err:  # noqa: BLE001 - openpi's way: the error as a text frame, then close
                    ws.send(f"{type(err).__name__}: {err}")
                    ws.close(code=1011, reason="Internal server error")
                    return
                reply["server_timing"] = {"infer_ms": 1000 * (time.perf_counter() - t0)}
                ws.send(msgpack_numpy.packb(reply))
        except ConnectionClosed:
            return

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalVLMServer:
    """The exact oracle (feasibility and judge on the SimRobot's scene state) behind an OpenAI-compatible API."""

    def __init__(self, robot, *, host: str = "127.0.0.1", port: int = 0, model: str = "findjax-oracle"):
        import jax

        from findjax.agent.feasibility import feasibility
        from findjax.agent.judge import judge

        self.robot, self.model = robot, model
        self._feasible = jax.jit(feasibility)
        self._judge = jax.jit(judge)
        z0 = jax.numpy.asarray(robot.scene_state(), jax.numpy.float32)  # compile now, not in the first request
        self._feasible(z0), self._judge(z0, z0, jax.numpy.int32(0))
        self._z_pre = None
        self._lock = threading.Lock()
        self.requests = 0
        srv = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def _send(self, status: int, payload: dict) -> None:
                data = json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self):  # noqa: N802
                if self.path.rstrip("/").endswith("/models"):
                    self._send(200, {"object": "list", "data": [{"id": srv.model, "object": "model"}]})
                else:
                    self._send(404, {"error": {"message": f"no route {self.path}", "type": "not_found"}})

            def do_POST(self):  # noqa: N802
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                if not self.path.rstrip("/").endswith("/chat/completions"):
                    self._send(404, {"error": {"message": f"no route {self.path}", "type": "not_found"}})
                    return
                try:
                    content = srv.answer(json.loads(body))
                except (ValueError, KeyError, TypeError) as err:
                    self._send(400, {"error": {"message": f"{type(err).__name__}: {err}",
                                               "type": "invalid_request_error"}})
                    return
                self._send(200, {"id": f"chatcmpl-local-{srv.requests}", "object": "chat.completion",
                                 "created": int(time.time()), "model": srv.model,
                                 "choices": [{"index": 0, "finish_reason": "stop",
                                              "message": {"role": "assistant", "content": content}}],
                                 "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0}})

        class Server(http.server.ThreadingHTTPServer):
            daemon_threads = True

        self._httpd = Server((host, port), Handler)
        self.host, self.port = host, self._httpd.server_address[1]
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="findjax-local-vlm", daemon=True)
        self._thread.start()

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}/v1"

    def answer(self, body: dict) -> str:
        """The JSON content answering one chat-completions request body."""
        import jax.numpy as jnp

        schema = ((body.get("response_format") or {}).get("json_schema") or {}).get("name")
        text = "\n".join(part["text"] if isinstance(part, dict) and part.get("type") == "text" else
                         (part if isinstance(part, str) else "")
                         for msg in body["messages"] for part in
                         (msg["content"] if isinstance(msg["content"], list) else [msg["content"]]))
        with self._lock:
            self.requests += 1
            z = jnp.asarray(self.robot.scene_state(), jnp.float32)
            if schema == "success_judgement" or "Instruction given to the robot" in text:
                m = re.search(r'Instruction given to the robot:\s*"([^"]+)"', text)
                task = _task_of(m.group(1)) if m else None
                if task is None:
                    raise ValueError("judgement request without a known task instruction")
                pre = self._z_pre if self._z_pre is not None else z
                ok = bool(self._judge(pre, z, jnp.int32(task)))
                return json.dumps({"reason": "oracle judge on the simulator's scene state", "success": ok})
            self._z_pre = z
            mask = np.asarray(self._feasible(z))
            return json.dumps({"reasoning": "oracle feasibility on the simulator's scene state",
                               "feasible_tasks": [t.name for t in TASKS if mask[t.id]]})

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_local_servers(robot, *, seed: int = 0) -> tuple[LocalPolicyServer, LocalVLMServer]:
    """Both stand-ins for ``robot`` (a SimRobot in ``ee_pose``); close them when done."""
    pol = LocalPolicyServer(robot, seed=seed)
    try:
        vlm = LocalVLMServer(robot)
    except BaseException:
        pol.close()
        raise
    log.info("local stand-ins: pi0.5 (base policy) at %s, VLM (oracle) at %s", pol.uri, vlm.base_url)
    return pol, vlm

