"""A client for openpi's websocket policy protocol (pi0.5 served by ``openpi/scripts/serve_policy.py``).

The protocol, as openpi's ``WebsocketPolicyServer`` and ``openpi_client.WebsocketClientPolicy`` speak it:

1. the client opens a websocket (no compression, no message-size limit), optionally with the header
   ``Authorization: Api-Key <key>``;
2. the server first sends one binary frame: its metadata, a msgpack'd dict;
3. then, per request, the client sends one binary frame (a msgpack'd observation dict) and the server answers one
   binary frame (a msgpack'd dict with ``"actions"``; openpi adds ``"server_timing"``);
4. a *text* frame instead of the answer is a server-side error (openpi sends the traceback, then closes with
   1011). ndarrays travel in :mod:`findjax.adapters.msgpack_numpy`'s format.

openpi's DROID pi0.5 (``pi05_droid``) reads ``observation/exterior_image_1_left`` and ``observation/wrist_image_left``
(224x224x3 uint8, resized with padding on the client), ``observation/joint_position`` (7),
``observation/gripper_position`` (1) and ``prompt``, and answers a (15, 8) chunk: 7 normalised joint velocities +
gripper position. DROID's own client executes 8 actions of a chunk before querying again (``open_loop_horizon``).

Failure handling (what the robot loop relies on):

- a lost connection, a refused or failed handshake, or a reply slower than ``timeout``: the connection is
  dropped (so a late reply can never be taken for the answer to a later request) and the request is re-sent on a
  fresh connection, reconnecting with exponential backoff; after ``max_retries`` re-sends or
  ``reconnect_attempts`` failed connects it raises :class:`PolicyServerLost` (:class:`PolicyTimeout` when the last
  failure was a timeout); the caller holds the robot still and decides;
- a text frame: :class:`PolicyServerError` with the server's text (not retried: the same input would fail again);
- a rejected key (HTTP 401/403 at the handshake): :class:`PolicyAuthError` at once;
- a reply without a valid ``actions`` array: :class:`PolicyProtocolError`.

``websockets`` is imported when the first connection opens, so importing this module costs nothing.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from findjax.adapters import msgpack_numpy
from findjax.adapters.robot import ACTION_CONVENTIONS, Observation

log = logging.getLogger(__name__)

# wire key -> source in an Observation: "images.<camera>", "joint_position", "joint_velocity", "gripper",
# "ee_pose", or "prompt" (the instruction passed to the call)
DROID_KEY_MAP: Mapping[str, str] = {
    "observation/exterior_image_1_left": "images.exterior",
    "observation/wrist_image_left": "images.wrist",
    "observation/joint_position": "joint_position",
    "observation/gripper_position": "gripper",
    "prompt": "prompt",
}
DROID_IMAGE_SIZE = (224, 224)
DROID_CHUNK = (15, 8)
DROID_OPEN_LOOP_HORIZON = 8
_SOURCES = ("joint_position", "joint_velocity", "gripper", "ee_pose", "prompt")


class PolicyServerLost(ConnectionError):
    """The policy server could not be reached (or re-reached) within the retry budget."""


class PolicyTimeout(PolicyServerLost, TimeoutError):
    """No answer within ``timeout`` on every try."""


class PolicyAuthError(PolicyServerLost, PermissionError):
    """The server rejected the handshake (HTTP 401/403): wrong or missing API key."""


class PolicyServerError(RuntimeError):
    """The server answered with a text frame: an error on its side. ``.text`` holds what it sent."""

    def __init__(self, text: str):
        super().__init__(f"policy server error:\n{text}")
        self.text = text


class PolicyProtocolError(RuntimeError):
    """The server's answer does not follow the protocol (not a dict, no valid ``actions``)."""


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an HxWxC uint8 image to fit (height, width) keeping its aspect ratio, centred, zero padding.

    Same geometry as openpi's ``image_tools.resize_with_pad`` (scale by the larger ratio, truncate, pad the rest
    equally, odd pixel at the bottom/right). Area interpolation when shrinking, bilinear when growing (OpenCV,
    imported lazily). Returns the input unchanged when it already has the size.
    """
    img = np.asarray(image)
    if img.ndim != 3:
        raise ValueError(f"resize_with_pad: expected an HxWxC image, got shape {img.shape}")
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return img
    import cv2  # noqa: PLC0415

    ratio = max(w / width, h / height)
    new_h, new_w = max(1, int(h / ratio)), max(1, int(w / ratio))
    interp = cv2.INTER_AREA if ratio > 1 else cv2.INTER_LINEAR
    resized = cv2.resize(img, (new_w, new_h), interpolation=interp)
    if resized.ndim == 2:
        resized = resized[:, :, None]
    out = np.zeros((height, width, img.shape[2]), dtype=img.dtype)
    top, left = (height - new_h) // 2, (width - new_w) // 2
    out[top : top + new_h, left : left + new_w] = resized
    return out


def make_request(
    obs: Observation,
    prompt: str,
    key_map: Mapping[str, str] = DROID_KEY_MAP,
    image_size: tuple[int, int] | None = DROID_IMAGE_SIZE,
) -> dict[str, Any]:
    """Build the wire observation dict for ``obs`` and ``prompt`` following ``key_map`` (wire key -> source).

    Images must be HxWx3 uint8 (resized with padding to ``image_size`` unless None); state vectors are sent
    as float32 and must be finite. Raises ValueError naming the field otherwise.
    """
    req: dict[str, Any] = {}
    for wire_key, source in key_map.items():
        if source == "prompt":
            if not isinstance(prompt, str) or not prompt:
                raise ValueError(f"{wire_key}: prompt must be a non-empty string, got {prompt!r}")
            req[wire_key] = prompt
        elif source.startswith("images."):
            cam = source[len("images."):]
            if cam not in obs.images:
                raise ValueError(f"{wire_key}: observation has no image {cam!r} (has {sorted(obs.images)})")
            img = np.asarray(obs.images[cam])
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"{wire_key}: image {cam!r} must be HxWx3 uint8, got {img.shape} {img.dtype}")
            if image_size is not None:
                img = resize_with_pad(img, *image_size)
            req[wire_key] = np.ascontiguousarray(img)
        elif source in _SOURCES:
            vec = np.asarray(getattr(obs, source), dtype=np.float32).reshape(-1)
            if not np.all(np.isfinite(vec)):
                raise ValueError(f"{wire_key}: observation field {source!r} is not finite: {vec}")
            req[wire_key] = vec
        else:
            raise ValueError(f"key_map[{wire_key!r}] = {source!r}: unknown source (use images.<camera> or {_SOURCES})")
    return req


def decode_actions(reply: Mapping[str, Any], action_dim: int = 8) -> np.ndarray:
    """The (H, action_dim) float64 action chunk of a server reply; PolicyProtocolError if missing or invalid."""
    if not isinstance(reply, Mapping):
        raise PolicyProtocolError(f"reply is a {type(reply).__name__}, expected a dict")
    if "actions" not in reply:
        raise PolicyProtocolError(f"reply has no 'actions' (keys: {sorted(map(str, reply))})")
    try:
        chunk = np.asarray(reply["actions"], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise PolicyProtocolError(f"reply 'actions' is not numeric: {err}") from err
    if chunk.ndim == 1:
        chunk = chunk[None]
    if chunk.ndim != 2 or chunk.shape[1] != action_dim or chunk.shape[0] < 1:
        raise PolicyProtocolError(f"reply 'actions' has shape {chunk.shape}, expected (H, {action_dim})")
    if not np.all(np.isfinite(chunk)):
        raise PolicyProtocolError("reply 'actions' contains non-finite values")
    return chunk


class OpenPIClient:
    """Blocking client for one openpi policy server. Not thread-safe: use it from one thread.

    ``infer(request)`` sends a wire-level dict and returns the decoded reply (like openpi's client);
    ``infer_chunk(obs, prompt)`` builds the request from an :class:`Observation` with ``key_map`` and returns the
    validated (H, 8) action chunk; ``chunked()`` gives a :class:`ChunkedPolicy` that hands out one action per step.
    The connection opens on :meth:`connect` or on the first request. ``api_key`` is sent, never logged.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        api_key: str | None = None,
        *,
        timeout: float = 30.0,
        key_map: Mapping[str, str] = DROID_KEY_MAP,
        action_convention: str = "joint_velocity",
        open_loop_horizon: int = DROID_OPEN_LOOP_HORIZON,
        action_dim: int = 8,
        image_size: tuple[int, int] | None = DROID_IMAGE_SIZE,
        connect_timeout: float = 5.0,
        max_retries: int = 2,
        reconnect_attempts: int = 5,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 8.0,
    ):
        if action_convention not in ACTION_CONVENTIONS:
            raise ValueError(f"action_convention must be one of {ACTION_CONVENTIONS}, got {action_convention!r}")
        if open_loop_horizon < 1:
            raise ValueError(f"open_loop_horizon must be >= 1, got {open_loop_horizon}")
        if timeout <= 0 or connect_timeout <= 0:
            raise ValueError(f"timeout and connect_timeout must be > 0, got {timeout}, {connect_timeout}")
        if max_retries < 0 or reconnect_attempts < 1:
            raise ValueError(f"max_retries must be >= 0 and reconnect_attempts >= 1, got {max_retries}, "
                             f"{reconnect_attempts}")
        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            self.uri += f":{port}"
        self._api_key = api_key
        self.timeout = float(timeout)
        self.key_map = dict(key_map)
        self.action_convention = action_convention
        self.open_loop_horizon = int(open_loop_horizon)
        self.action_dim = int(action_dim)
        self.image_size = image_size
        self.connect_timeout = float(connect_timeout)
        self.max_retries = int(max_retries)
        self.reconnect_attempts = int(reconnect_attempts)
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self._conn = None
        self._metadata: dict | None = None
        self._packer = msgpack_numpy.Packer()
        self._closing = threading.Event()
        self.n_requests = 0
        self.n_connects = 0
        self.last_latency_s: float | None = None
        self.last_retries = 0  # re-sends the last successful request needed
        self.last_retry_s = 0.0  # and how long its answer was late because of them
        self.last_retry_errors: list[str] = []

    def __repr__(self) -> str:
        auth = "with api key" if self._api_key else "no api key"
        return f"OpenPIClient({self.uri!r}, {auth}, convention={self.action_convention!r})"

    # -- connection -------------------------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        """The server's metadata (connects if needed)."""
        if self._conn is None:
            self.connect()
        return self._metadata or {}

    @property
    def connected(self) -> bool:
        return self._conn is not None

    def connect(self) -> dict:
        """Open the connection (retrying with backoff) and return the server's metadata."""
        self._ensure_connected()
        return self._metadata or {}

    def close(self) -> None:
        """Close the connection; a later request reconnects. Interrupts a backoff sleep in another thread."""
        self._closing.set()
        self._drop("closed by the client")
        self._closing.clear()

    def __enter__(self) -> OpenPIClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _drop(self, why: str) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            log.info("openpi: dropping connection to %s (%s)", self.uri, why)
            try:
                conn.close()
            except Exception:  # noqa: BLE001 - closing a broken socket may fail in many ways; it is gone anyway
                pass

    def _open_once(self):
        import inspect  # noqa: PLC0415

        from websockets.sync.client import connect  # noqa: PLC0415

        headers = {"Authorization": f"Api-Key {self._api_key}"} if self._api_key else None
        extra = {}
        if "legacy" in inspect.signature(connect).parameters:  # websockets >= 17: a long-lived connection object
            extra["legacy"] = True
        conn = connect(self.uri, compression=None, max_size=None, additional_headers=headers,
                       open_timeout=self.connect_timeout, close_timeout=1.0, **extra)
        try:
            first = conn.recv(timeout=self.timeout)
            if isinstance(first, str):
                raise PolicyServerError(first)
            metadata = msgpack_numpy.unpackb(first)
            if not isinstance(metadata, dict):
                raise PolicyProtocolError(f"server metadata is a {type(metadata).__name__}, expected a dict")
        except BaseException:
            conn.close()
            raise
        return conn, metadata

    def _ensure_connected(self):
        if self._conn is not None:
            return self._conn
        from websockets.exceptions import InvalidHandshake, InvalidStatus, WebSocketException  # noqa: PLC0415

        delay = self.backoff_initial_s
        last: BaseException | None = None
        for attempt in range(1, self.reconnect_attempts + 1):
            try:
                self._conn, self._metadata = self._open_once()
                self.n_connects += 1
                log.info("openpi: connected to %s (attempt %d), metadata keys %s", self.uri, attempt,
                         sorted(map(str, self._metadata)))
                return self._conn
            except InvalidStatus as err:
                status = err.response.status_code
                if status in (401, 403):
                    raise PolicyAuthError(f"policy server {self.uri} rejected the handshake: HTTP {status}") from err
                last = err
            except (OSError, TimeoutError, InvalidHandshake, WebSocketException) as err:
                last = err
            log.warning("openpi: connect to %s failed (attempt %d/%d): %s", self.uri, attempt,
                        self.reconnect_attempts, last)
            if attempt < self.reconnect_attempts:
                if self._closing.wait(delay):
                    break
                delay = min(self.backoff_max_s, delay * 2)
        raise PolicyServerLost(f"policy server {self.uri} unreachable after {self.reconnect_attempts} attempts: "
                               f"{last}") from last

    # -- requests ---------------------------------------------------------------------------------------------
    def infer(self, request: Mapping[str, Any]) -> dict:
        """Send one observation dict and return the server's reply dict (see the module doc for failures)."""
        from websockets.exceptions import ConnectionClosed  # noqa: PLC0415

        payload = self._packer.pack(dict(request))
        last: BaseException | None = None
        t_first = time.perf_counter()
        self.last_retries, self.last_retry_s, self.last_retry_errors = 0, 0.0, []
        for attempt in range(self.max_retries + 1):
            if attempt:
                self.last_retries = attempt
                self.last_retry_errors.append(f"{type(last).__name__}: {last}"[:300])
            conn = self._ensure_connected()
            t0 = time.perf_counter()
            try:
                conn.send(payload)
                reply = conn.recv(timeout=self.timeout)
            except TimeoutError as err:
                last = PolicyTimeout(f"no reply from {self.uri} within {self.timeout:g} s")
                last.__cause__ = err
                self._drop("reply timed out")
                log.warning("openpi: request %d timed out after %.3g s (try %d/%d)", self.n_requests + 1,
                            self.timeout, attempt + 1, self.max_retries + 1)
                continue
            except (ConnectionClosed, OSError) as err:
                last = PolicyServerLost(f"connection to {self.uri} lost: {err}")
                last.__cause__ = err
                self._drop(f"connection lost: {err}")
                log.warning("openpi: connection lost during request %d (try %d/%d): %s", self.n_requests + 1,
                            attempt + 1, self.max_retries + 1, err)
                continue
            if isinstance(reply, str):
                self._drop("server sent an error")
                raise PolicyServerError(reply)
            try:
                out = msgpack_numpy.unpackb(reply)
            except Exception as err:  # noqa: BLE001 - msgpack raises several types for garbage
                self._drop("undecodable reply")
                raise PolicyProtocolError(f"reply is not valid msgpack: {type(err).__name__}: {err}") from err
            if not isinstance(out, dict):
                raise PolicyProtocolError(f"reply is a {type(out).__name__}, expected a dict")
            self.n_requests += 1
            self.last_latency_s = time.perf_counter() - t0
            if attempt:  # an outage absorbed by the re-sends / reconnects: how long the answer was late
                self.last_retry_s = t0 - t_first
            return out
        assert last is not None
        raise last

    def make_request(self, obs: Observation, prompt: str) -> dict[str, Any]:
        """The wire dict for ``obs`` and ``prompt`` under this client's ``key_map`` and ``image_size``."""
        return make_request(obs, prompt, self.key_map, self.image_size)

    def infer_chunk(self, obs: Observation | Mapping[str, Any], prompt: str | None = None) -> np.ndarray:
        """Query the server and return the validated (H, action_dim) chunk.

        ``obs`` is an :class:`Observation` (mapped with ``key_map``) or an already-built wire dict.
        """
        if isinstance(obs, Observation):
            request = self.make_request(obs, prompt)
        else:
            request = dict(obs)
            if prompt is not None:
                for wire_key, source in self.key_map.items():
                    if source == "prompt":
                        request[wire_key] = prompt
        return decode_actions(self.infer(request), self.action_dim)

    def chunked(self, open_loop_horizon: int | None = None) -> ChunkedPolicy:
        return ChunkedPolicy(self, open_loop_horizon)


class ChunkedPolicy:
    """One action per call from the server's chunks: re-queries after ``open_loop_horizon`` steps.

    It also re-queries when the chunk runs out (a horizon longer than the chunk), when the prompt changes, and
    after :meth:`reset` (call it at each episode start). Returned actions are copies, in the client's convention.
    """

    def __init__(self, client: OpenPIClient, open_loop_horizon: int | None = None):
        horizon = client.open_loop_horizon if open_loop_horizon is None else int(open_loop_horizon)
        if horizon < 1:
            raise ValueError(f"open_loop_horizon must be >= 1, got {horizon}")
        self.client = client
        self.open_loop_horizon = horizon
        self.action_convention = client.action_convention
        self.chunk: np.ndarray | None = None
        self.step_in_chunk = 0
        self.n_queries = 0
        self._prompt: str | None = None

    def reset(self) -> None:
        self.chunk, self.step_in_chunk, self._prompt = None, 0, None

    def needs_query(self, prompt: str | None = None) -> bool:
        return (self.chunk is None or prompt != self._prompt
                or self.step_in_chunk >= min(self.open_loop_horizon, len(self.chunk)))

    def __call__(self, obs: Observation | Mapping[str, Any], prompt: str | None = None) -> np.ndarray:
        if self.needs_query(prompt):
            self.chunk = self.client.infer_chunk(obs, prompt)
            self.step_in_chunk = 0
            self._prompt = prompt
            self.n_queries += 1
        action = self.chunk[self.step_in_chunk].copy()
        self.step_in_chunk += 1
        return action
