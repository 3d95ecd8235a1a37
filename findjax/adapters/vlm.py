"""The VLM agent: feasible-task selection and paired-image success judgement over an OpenAI-compatible API.

Any endpoint that speaks ``POST {base_url}/chat/completions`` works (OpenAI, vLLM, SGLang, Ollama, LM Studio...).
The key comes from the environment variable named in ``VLMConfig.api_key_env``; the config never holds it and the
agent never logs it. The ``openai`` SDK is imported when an agent is built, OpenCV when the first image is encoded.

Answers are asked for as strict JSON-schema structured output and validated here again (a server may ignore
``response_format``):

- selection ``{"reasoning": str, "feasible_tasks": [task, ...]}``; a task is a short name (``cube_into_bowl``) or
  the instruction (``Put a cube into the bowl``), matched ignoring case, surrounding quotes/periods and repeated
  spaces; unknown names are dropped and logged; an answer whose names are *all* unknown is invalid; an empty list
  is a valid "nothing is feasible" (the caller should call a person);
- judgement ``{"reason": str, "success": bool}``; ``success`` must be a JSON boolean.

Attempts: ``1 + max_retries`` per call, each bounded by ``timeout_s`` of wall clock. A timeout, a lost connection,
HTTP 408/409/429/5xx or an invalid answer (malformed JSON, wrong types, a required field missing, all names
unknown) is retried after ``retry_backoff_s * 2**k``, or after the response's ``Retry-After`` when that is longer
(one longer than ``retry_after_max_s`` ends the call); other HTTP errors (400, 401, 404...) end the call at once. A call that ends without a valid answer:

- ``judge``: ``JudgeResult(success=None, valid=False)``: the episode is *unjudged*; keep it out of the reward and
  the curriculum, never count it as a failure;
- ``select_feasible``: the last valid feasible set, marked ``valid=False, fallback=True``; with none yet,
  :class:`NeedsHuman` is raised (stop and ask a person).

Every call records its wall-clock latency (all attempts included) and each attempt's, on the result and in
``agent.calls``. Prompts live in ``findjax/adapters/prompts/`` (``$task_list`` and ``$instruction`` placeholders).

Images are sent as base64 data URLs, PNG by default (lossless: the judge compares small changes) or JPEG (smaller,
faster uploads). They are encoded with OpenCV, already a core dependency of findjax, rather than a hand-written
encoder: C speed, both formats, and a resize for ``image_max_side``.
"""
from __future__ import annotations

import base64
import json
import logging
import os
import re
import string
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from findjax.tasks import TASKS, Task

log = logging.getLogger(__name__)

PROMPTS_DIR = Path(__file__).resolve().parent / "prompts"
_RETRYABLE_STATUS = (408, 409, 429)


class VLMConfig(NamedTuple):
    model: str  # the endpoint's model name
    base_url: str | None = None  # None: the SDK's default (OPENAI_BASE_URL or api.openai.com)
    api_key_env: str = "OPENAI_API_KEY"  # name of the environment variable holding the key
    timeout_s: float = 30.0  # per attempt, wall clock (a body trickled byte by byte is cut off too)
    max_retries: int = 2  # attempts after the first, for transient errors and invalid answers
    retry_backoff_s: float = 0.5  # sleep before retry k (0-based): retry_backoff_s * 2**k
    sdk_max_retries: int = 0  # the openai SDK's own HTTP retries inside one attempt (0: ours only)
    retry_after_max_s: float = 30.0  # a Retry-After longer than this ends the call (unjudged) instead of waiting
    temperature: float | None = 0.0
    max_tokens: int | None = 512
    max_tokens_param: str = "max_tokens"  # or "max_completion_tokens" (OpenAI's reasoning models need it)
    image_format: str = "png"  # "png" or "jpeg"
    jpeg_quality: int = 90
    image_max_side: int | None = None  # downscale larger images (keeps aspect) before sending
    image_detail: str | None = None  # OpenAI's image_url detail: "low", "high", "auto" or None (omit)
    structured_output: bool = True  # send response_format json_schema (strict)
    prompts_dir: str | None = None  # None: findjax/adapters/prompts


class SelectionResult(NamedTuple):
    feasible: np.ndarray  # bool[num_tasks]
    names: tuple[str, ...]  # short names of the feasible tasks
    latency_s: float  # whole call, all attempts
    raw: str | None  # the model's last answer text (for the audit log)
    valid: bool  # the VLM gave a valid answer in this call
    fallback: bool = False  # feasible is the last valid set, not this call's answer
    dropped: tuple[str, ...] = ()  # unknown names the model gave
    reasoning: str = ""
    attempts: int = 1
    attempt_latencies_s: tuple[float, ...] = ()
    error: str | None = None  # why the call failed (last attempt), None when valid


class JudgeResult(NamedTuple):
    success: bool | None  # None: unjudged (no valid verdict) - never a failure
    latency_s: float
    valid: bool
    reason: str
    raw: str | None = None
    attempts: int = 1
    attempt_latencies_s: tuple[float, ...] = ()
    error: str | None = None

    @property
    def unjudged(self) -> bool:
        return self.success is None


class CallRecord(NamedTuple):
    kind: str  # "select" or "judge"
    latency_s: float
    valid: bool
    attempts: int
    error: str | None


class NeedsHuman(RuntimeError):
    """The agent cannot go on without a person (no valid feasible set, ever). ``.result`` is the failed call."""

    def __init__(self, message: str, result: SelectionResult | None = None):
        super().__init__(message)
        self.result = result


class AnswerError(ValueError):
    """A model answer that does not satisfy the schema."""


def _norm(s: str) -> str:
    return re.sub(r"\s+", " ", s.strip().strip("\"'`.").strip()).casefold()


def selection_schema(tasks: Sequence[Task] = TASKS) -> dict:
    return {
        "type": "object",
        "properties": {
            "reasoning": {"type": "string"},
            "feasible_tasks": {"type": "array", "items": {"type": "string", "enum": [t.name for t in tasks]}},
        },
        "required": ["reasoning", "feasible_tasks"],
        "additionalProperties": False,
    }


JUDGE_SCHEMA = {
    "type": "object",
    "properties": {"reason": {"type": "string"}, "success": {"type": "boolean"}},
    "required": ["reason", "success"],
    "additionalProperties": False,
}


def parse_json_answer(content: str | None) -> dict:
    """The JSON object in a model answer (tolerates a surrounding ```json fence); AnswerError otherwise."""
    if content is not None and not isinstance(content, str):
        raise AnswerError(f"answer is a {type(content).__name__}, expected text")
    if content is None or not content.strip():
        raise AnswerError("empty answer")
    text = content.strip()
    fenced = re.fullmatch(r"```[a-zA-Z0-9_-]*\s*(.*?)\s*```", text, flags=re.DOTALL)
    if fenced:
        text = fenced.group(1)
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        raise AnswerError(f"malformed JSON: {err}") from err
    if not isinstance(obj, dict):
        raise AnswerError(f"answer is a JSON {type(obj).__name__}, expected an object")
    return obj


def parse_selection(obj: dict, tasks: Sequence[Task] = TASKS) -> tuple[np.ndarray, tuple[str, ...], tuple[str, ...]]:
    """(feasible mask, known short names, dropped names) from a parsed selection answer."""
    _require(obj, selection_schema(tasks)["required"])
    if not isinstance(obj["reasoning"], str):
        raise AnswerError(f"'reasoning' must be a string, got {type(obj['reasoning']).__name__}")
    items = obj.get("feasible_tasks")
    if not isinstance(items, list):
        raise AnswerError(f"'feasible_tasks' must be a list, got {type(items).__name__}")
    lookup = {}
    for t in tasks:
        lookup[_norm(t.name)] = t.id
        lookup[_norm(t.instruction)] = t.id
    mask = np.zeros(len(tasks), dtype=bool)
    dropped = []
    for item in items:
        tid = lookup.get(_norm(item)) if isinstance(item, str) else None
        if tid is None:
            dropped.append(item if isinstance(item, str) else repr(item))
        else:
            mask[tid] = True
    if items and not mask.any():
        raise AnswerError(f"no known task names in {items!r}")
    return mask, tuple(t.name for t in tasks if mask[t.id]), tuple(dropped)


def _require(obj: dict, fields) -> None:
    missing = [f for f in fields if f not in obj]
    if missing:
        raise AnswerError(f"answer lacks the schema's required field(s) {missing}")


def parse_judgement(obj: dict) -> tuple[bool, str]:
    _require(obj, JUDGE_SCHEMA["required"])
    success = obj.get("success")
    if not isinstance(success, bool):
        raise AnswerError(f"'success' must be a JSON boolean, got {success!r}")
    reason = obj.get("reason", "")
    if not isinstance(reason, str):
        raise AnswerError(f"'reason' must be a string, got {type(reason).__name__}")
    return success, reason


def encode_image(image: np.ndarray, fmt: str = "png", jpeg_quality: int = 90, max_side: int | None = None) -> str:
    """An RGB uint8 image (HxWx3 or HxW) as a ``data:image/...;base64,`` URL."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"image must be HxWx3 (RGB) or HxW uint8, got shape {img.shape} dtype {img.dtype}")
    if fmt not in ("png", "jpeg"):
        raise ValueError(f"image format must be 'png' or 'jpeg', got {fmt!r}")
    import cv2  # noqa: PLC0415

    if max_side is not None and max(img.shape[:2]) > max_side:
        s = max_side / max(img.shape[:2])
        img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                         interpolation=cv2.INTER_AREA)
    bgr = img[..., ::-1] if img.ndim == 3 else img
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", np.ascontiguousarray(bgr), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode the image as {fmt}")
    return f"data:image/{fmt};base64," + base64.b64encode(buf.tobytes()).decode("ascii")


class _Outcome(NamedTuple):
    parsed: Any
    raw: str | None
    attempts: int
    latency_s: float
    attempt_latencies_s: tuple[float, ...]
    error: str | None


class VLMAgent:
    """Feasibility selection and success judgement with one OpenAI-compatible endpoint.

    ``client`` may be given (an ``openai.OpenAI`` or anything with ``chat.completions.create``); otherwise one is
    built from ``config`` with the key read from ``os.environ[config.api_key_env]``.
    """

    def __init__(self, config: VLMConfig, *, tasks: Sequence[Task] = TASKS, client: Any = None):
        import openai  # noqa: PLC0415

        _check_config(config)
        self.config = config
        self.tasks = tuple(tasks)
        self._openai = openai
        if client is None:
            key = os.environ.get(config.api_key_env)
            if not key:
                raise ValueError(
                    f"VLMConfig.api_key_env: environment variable {config.api_key_env!r} is not set (set it to the "
                    "endpoint's key; any non-empty value for a local server that needs none)"
                )
            kwargs: dict[str, Any] = {"api_key": key, "timeout": config.timeout_s,
                                      "max_retries": config.sdk_max_retries}
            if config.base_url is not None:
                kwargs["base_url"] = config.base_url
            client = openai.OpenAI(**kwargs)
        self.client = client
        pdir = Path(config.prompts_dir) if config.prompts_dir is not None else PROMPTS_DIR
        self.prompts = {name: _read_prompt(pdir, name) for name in
                        ("select_feasible.system", "select_feasible.user", "judge.system", "judge.user")}
        self._schema_select = selection_schema(self.tasks)
        self.last_feasible: np.ndarray | None = None
        self.last_feasible_names: tuple[str, ...] = ()
        self.calls: list[CallRecord] = []

    def __repr__(self) -> str:
        return (f"VLMAgent(model={self.config.model!r}, base_url={self.config.base_url!r}, "
                f"key from ${self.config.api_key_env})")

    # -- public calls -----------------------------------------------------------------------------------------
    def select_feasible(self, scene_image: np.ndarray) -> SelectionResult:
        """Which tasks are feasible in the scene; falls back to the last valid set, or raises NeedsHuman."""
        task_list = "\n".join(f"- {t.name}: {t.instruction}" for t in self.tasks)
        system = string.Template(self.prompts["select_feasible.system"]).substitute(task_list=task_list)
        user = string.Template(self.prompts["select_feasible.user"]).substitute(task_list=task_list)
        messages = [
            {"role": "system", "content": system},
            {"role": "user", "content": [{"type": "text", "text": user}, self._image_part(scene_image)]},
        ]

        def parse(obj):
            reasoning = obj.get("reasoning", "")
            return (*parse_selection(obj, self.tasks), reasoning if isinstance(reasoning, str) else "")

        out = self._complete("select", messages, "feasible_tasks", self._schema_select, parse)
        if out.parsed is not None:
            mask, names, dropped, reasoning = out.parsed
            if dropped:
                log.warning("VLM selection: dropped unknown task names %s", list(dropped))
            self.last_feasible, self.last_feasible_names = mask.copy(), names
            return SelectionResult(mask, names, out.latency_s, out.raw, True, False, dropped, reasoning,
                                   out.attempts, out.attempt_latencies_s, None)
        if self.last_feasible is None:
            result = SelectionResult(np.zeros(len(self.tasks), dtype=bool), (), out.latency_s, out.raw, False,
                                     False, (), "", out.attempts, out.attempt_latencies_s, out.error)
            log.error("VLM selection failed with no earlier feasible set to fall back on: %s", out.error)
            raise NeedsHuman(f"feasible-task selection gave no valid answer ({out.error}) and there is no earlier "
                             "feasible set to fall back on", result)
        log.warning("VLM selection failed (%s); falling back to the last valid feasible set %s", out.error,
                    list(self.last_feasible_names))
        return SelectionResult(self.last_feasible.copy(), self.last_feasible_names, out.latency_s, out.raw, False,
                               True, (), "", out.attempts, out.attempt_latencies_s, out.error)

    def judge(self, pre_image: np.ndarray, post_image: np.ndarray, instruction: str) -> JudgeResult:
        """Did the robot do ``instruction`` (a task's instruction or short name) between the two images?"""
        task = self._task(instruction)
        user = string.Template(self.prompts["judge.user"]).substitute(instruction=task.instruction)
        system = string.Template(self.prompts["judge.system"]).substitute(instruction=task.instruction)
        messages = [
            {"role": "system", "content": system},
            {"role": "user", "content": [
                {"type": "text", "text": user},
                {"type": "text", "text": "Image 1 (before):"}, self._image_part(pre_image),
                {"type": "text", "text": "Image 2 (after):"}, self._image_part(post_image),
            ]},
        ]
        out = self._complete("judge", messages, "success_judgement", JUDGE_SCHEMA, parse_judgement)
        if out.parsed is None:
            log.warning("VLM judge gave no valid verdict for %r after %d attempts (%s): episode left unjudged",
                        task.name, out.attempts, out.error)
            return JudgeResult(None, out.latency_s, False, "", out.raw, out.attempts, out.attempt_latencies_s,
                               out.error)
        success, reason = out.parsed
        return JudgeResult(success, out.latency_s, True, reason, out.raw, out.attempts, out.attempt_latencies_s, None)

    # -- plumbing ---------------------------------------------------------------------------------------------
    def _task(self, instruction: str) -> Task:
        if isinstance(instruction, str):
            for t in self.tasks:
                if _norm(instruction) in (_norm(t.name), _norm(t.instruction)):
                    return t
        raise ValueError(f"judge: unknown task {instruction!r}; known: {', '.join(t.name for t in self.tasks)}")

    def _image_part(self, image: np.ndarray) -> dict:
        cfg = self.config
        url = encode_image(image, cfg.image_format, cfg.jpeg_quality, cfg.image_max_side)
        image_url: dict[str, Any] = {"url": url}
        if cfg.image_detail is not None:
            image_url["detail"] = cfg.image_detail
        return {"type": "image_url", "image_url": image_url}

    def _complete(self, kind: str, messages: list, schema_name: str, schema: dict, parse) -> _Outcome:
        cfg, oa = self.config, self._openai
        kwargs: dict[str, Any] = {"model": cfg.model, "messages": messages, "timeout": cfg.timeout_s}
        if cfg.temperature is not None:
            kwargs["temperature"] = cfg.temperature
        if cfg.max_tokens is not None:
            kwargs[cfg.max_tokens_param] = cfg.max_tokens
        if cfg.structured_output:
            kwargs["response_format"] = {"type": "json_schema",
                                         "json_schema": {"name": schema_name, "schema": schema, "strict": True}}
        t_call = time.perf_counter()
        lat: list[float] = []
        raw: str | None = None
        error: str | None = None
        parsed = None
        attempts = 0
        wait_s = 0.0
        for attempt in range(cfg.max_retries + 1):
            if attempt:
                time.sleep(max(wait_s, cfg.retry_backoff_s * 2 ** (attempt - 1)))
            attempts += 1
            t0 = time.perf_counter()
            retry = True
            wait_s = 0.0
            try:
                resp = _call_within(lambda: self.client.chat.completions.create(**kwargs), cfg.timeout_s)
            except (oa.APITimeoutError, _WallClockTimeout):
                error = f"timeout after {cfg.timeout_s:g} s"
            except oa.APIConnectionError as err:
                error = f"connection error: {type(err.__cause__ or err).__name__}"
            except oa.APIStatusError as err:
                error = f"HTTP {err.status_code}"
                retry = err.status_code in _RETRYABLE_STATUS or err.status_code >= 500
                after = _retry_after_s(err)
                if after is not None and retry:
                    if after > cfg.retry_after_max_s:
                        error += f" (Retry-After {after:g} s exceeds retry_after_max_s {cfg.retry_after_max_s:g})"
                        retry = False
                    else:
                        wait_s = after
                        error += f" (Retry-After {after:g} s)"
            except (oa.APIError, ValueError) as err:  # e.g. a 200 whose body is not JSON (the SDK's JSONDecodeError)
                error = f"bad response: {type(err).__name__}: {err}"
            else:
                try:
                    raw, refusal = _message_text(resp)
                    if raw is None and refusal:
                        raise AnswerError(f"model refused: {refusal}")
                    parsed = parse(parse_json_answer(raw))
                    error = None
                except AnswerError as err:
                    error = f"invalid answer: {err}"
            lat.append(time.perf_counter() - t0)
            if parsed is not None:
                break
            log.warning("VLM %s attempt %d/%d failed: %s", kind, attempt + 1, cfg.max_retries + 1, error)
            if not retry:
                break
        total = time.perf_counter() - t_call
        self.calls.append(CallRecord(kind, total, parsed is not None, attempts, error))
        return _Outcome(parsed, raw, attempts, total, tuple(lat), error)


class _WallClockTimeout(TimeoutError):
    pass


def _call_within(fn, timeout_s: float):
    """``fn()`` in a daemon thread, waited for at most ``timeout_s`` seconds of wall clock (the SDK's own timeout
    bounds each read, not the whole response). A call cut off goes on in its thread until the SDK gives up."""
    import threading

    box: dict[str, Any] = {}

    def run():
        try:
            box["value"] = fn()
        except BaseException as err:  # noqa: BLE001 - handed to the caller
            box["error"] = err

    th = threading.Thread(target=run, name="findjax-vlm-call", daemon=True)
    th.start()
    th.join(timeout_s)
    if th.is_alive():
        raise _WallClockTimeout(f"no complete answer within {timeout_s:g} s")
    if "error" in box:
        raise box["error"]
    return box["value"]


def _retry_after_s(err: Any) -> float | None:
    """Seconds asked for by a response's ``Retry-After`` (seconds or an HTTP date), or None."""
    try:
        value = err.response.headers.get("retry-after")
    except AttributeError:
        return None
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    from email.utils import parsedate_to_datetime

    try:
        return max(0.0, parsedate_to_datetime(value).timestamp() - time.time())
    except (TypeError, ValueError):
        return None


def _message_text(resp: Any) -> tuple[str | None, str | None]:
    """(content, refusal) of the first choice of a chat completion, tolerating malformed responses."""
    try:
        choices = resp.choices
        message = choices[0].message if choices else None
    except (AttributeError, TypeError, IndexError, KeyError) as err:
        raise AnswerError(f"response has no choices[0].message ({type(err).__name__})") from err
    if message is None:
        return None, None
    content = getattr(message, "content", None)
    if content is not None and not isinstance(content, str):
        raise AnswerError(f"message content is a {type(content).__name__}, expected text")
    refusal = getattr(message, "refusal", None)
    return content, refusal if isinstance(refusal, str) else None


def _read_prompt(pdir: Path, name: str) -> str:
    path = pdir / f"{name}.txt"
    try:
        return path.read_text(encoding="utf-8")
    except OSError as err:
        raise FileNotFoundError(f"VLM prompt file missing: {path}") from err


def _check_config(cfg: VLMConfig) -> None:
    if not isinstance(cfg.model, str) or not cfg.model:
        raise ValueError(f"VLMConfig.model must be a non-empty string, got {cfg.model!r}")
    if not cfg.timeout_s > 0:
        raise ValueError(f"VLMConfig.timeout_s must be > 0, got {cfg.timeout_s}")
    if cfg.max_retries < 0 or cfg.sdk_max_retries < 0:
        raise ValueError(f"VLMConfig.max_retries / sdk_max_retries must be >= 0, got {cfg.max_retries}, "
                         f"{cfg.sdk_max_retries}")
    if cfg.retry_after_max_s < 0:
        raise ValueError(f"VLMConfig.retry_after_max_s must be >= 0, got {cfg.retry_after_max_s}")
    if cfg.retry_backoff_s < 0:
        raise ValueError(f"VLMConfig.retry_backoff_s must be >= 0, got {cfg.retry_backoff_s}")
    if cfg.image_format not in ("png", "jpeg"):
        raise ValueError(f"VLMConfig.image_format must be 'png' or 'jpeg', got {cfg.image_format!r}")
    if cfg.max_tokens_param not in ("max_tokens", "max_completion_tokens"):
        raise ValueError(f"VLMConfig.max_tokens_param must be 'max_tokens' or 'max_completion_tokens', got "
                         f"{cfg.max_tokens_param!r}")
    if not cfg.api_key_env:
        raise ValueError("VLMConfig.api_key_env must name an environment variable")
