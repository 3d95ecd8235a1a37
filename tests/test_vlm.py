"""VLM agent over an OpenAI-compatible API, against a fake server on loopback, with the real openai SDK."""
import base64
import logging

import numpy as np
import pytest

from findjax import tasks
import fakes
from findjax.adapters import vlm

KEY_ENV = "FINDJAX_TEST_VLM_KEY"
KEY = "sk-test-9f8e7d6c5b4a-never-log-me"


@pytest.fixture
def key(monkeypatch):
    monkeypatch.setenv(KEY_ENV, KEY)
    return KEY


def _agent(server, **kw):
    kw.setdefault("timeout_s", 1.0)
    kw.setdefault("retry_backoff_s", 0.01)
    kw.setdefault("max_retries", 2)
    return vlm.VLMAgent(vlm.VLMConfig(model="fake-vlm", base_url=server.base_url, api_key_env=KEY_ENV, **kw))


def _img(h=48, w=64, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _decode_data_url(url):
    import cv2

    header, b64 = url.split(",", 1)
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
    return header, bgr[..., ::-1]


def _images_in(body):
    return [part["image_url"]["url"] for msg in body["messages"] if isinstance(msg["content"], list)
            for part in msg["content"] if part["type"] == "image_url"]


# --- selection ---------------------------------------------------------------------------------------------------


def test_selection_good_answer_and_request_shape(key):
    answer = fakes.selection_answer(["cube_into_bowl", "open the drawer.", "  Hang the mug on the mug tree "])
    img = _img()
    with fakes.FakeOpenAIServer(script=[fakes.Ok(answer)], lifetime_s=20) as srv:
        agent = _agent(srv)
        res = agent.select_feasible(img)
    assert res.valid and not res.fallback and res.dropped == () and res.attempts == 1
    np.testing.assert_array_equal(res.feasible, [1, 0, 0, 0, 1, 0, 1, 0])
    assert res.names == ("cube_into_bowl", "open_drawer", "hang_mug")
    assert res.reasoning == "fake scene reasoning" and res.raw == answer
    assert res.latency_s > 0 and len(res.attempt_latencies_s) == 1
    body = srv.requests[0]
    assert body["model"] == "fake-vlm" and body["temperature"] == 0.0
    fmt = body["response_format"]
    assert fmt["type"] == "json_schema" and fmt["json_schema"]["strict"] is True
    assert fmt["json_schema"]["schema"]["properties"]["feasible_tasks"]["items"]["enum"] == list(tasks.NAMES)
    system = body["messages"][0]["content"]
    assert all(t.instruction in system and t.name in system for t in tasks.TASKS)
    assert "$task_list" not in system
    (url,) = _images_in(body)
    header, decoded = _decode_data_url(url)
    assert header == "data:image/png;base64"
    np.testing.assert_array_equal(decoded, img)  # lossless, RGB order preserved
    assert srv.auth_headers == [f"Bearer {key}"]


def test_unknown_task_names_dropped_and_logged(key, caplog):
    answer = fakes.selection_answer(["close_drawer", "juggle the cubes", 7])
    with fakes.FakeOpenAIServer(script=[fakes.Ok(answer)], lifetime_s=20) as srv, \
            caplog.at_level(logging.WARNING, logger="findjax.adapters.vlm"):
        res = _agent(srv).select_feasible(_img())
    assert res.valid and res.names == ("close_drawer",)
    assert res.dropped == ("juggle the cubes", "7")
    assert "juggle the cubes" in caplog.text


def test_all_unknown_names_is_invalid_and_retried(key):
    script = [fakes.Ok(fakes.selection_answer(["fly", "swim"])), fakes.Ok(fakes.selection_answer(["stack"]))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        res = _agent(srv).select_feasible(_img())
    assert res.valid and res.attempts == 2 and res.names == ("stack",) and len(srv.requests) == 2


def test_empty_feasible_list_is_a_valid_answer(key):
    with fakes.FakeOpenAIServer(script=[fakes.Ok(fakes.selection_answer([]))], lifetime_s=20) as srv:
        res = _agent(srv).select_feasible(_img())
    assert res.valid and not res.feasible.any() and res.names == ()


def test_selection_falls_back_to_last_valid_set_then_needs_human(key):
    script = [fakes.Ok(fakes.selection_answer(["unstack", "open_drawer"]))] + [fakes.Ok("not json at all")] * 3
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        agent = _agent(srv)
        first = agent.select_feasible(_img())
        second = agent.select_feasible(_img())
    assert first.valid and first.names == ("unstack", "open_drawer")
    assert not second.valid and second.fallback and second.attempts == 3
    np.testing.assert_array_equal(second.feasible, first.feasible)
    assert second.names == first.names and "malformed JSON" in second.error
    with fakes.FakeOpenAIServer(script=[fakes.Fail(500)] * 3, lifetime_s=20) as srv:
        fresh = _agent(srv)
        with pytest.raises(vlm.NeedsHuman, match="no earlier feasible set") as info:
            fresh.select_feasible(_img())
    assert info.value.result is not None and info.value.result.attempts == 3 and not info.value.result.valid
    assert [c.valid for c in fresh.calls] == [False]


# --- judge -------------------------------------------------------------------------------------------------------


def test_judge_good_answers_and_images(key):
    pre, post = _img(seed=1), _img(seed=2)
    script = [fakes.Ok(fakes.judge_answer(True, "cube now in bowl")),
              fakes.Ok("```json\n" + fakes.judge_answer(False, "drawer still shut") + "\n```")]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        agent = _agent(srv)
        yes = agent.judge(pre, post, "Put a cube into the bowl")
        no = agent.judge(pre, post, "open_drawer")
    assert (yes.success, yes.valid, yes.reason, yes.unjudged) == (True, True, "cube now in bowl", False)
    assert (no.success, no.valid, no.reason) == (False, True, "drawer still shut")
    body = srv.requests[0]
    assert body["response_format"]["json_schema"]["schema"] == vlm.JUDGE_SCHEMA
    texts = [p["text"] for p in body["messages"][1]["content"] if p["type"] == "text"]
    assert '"Put a cube into the bowl"' in texts[0]
    urls = _images_in(body)
    assert len(urls) == 2
    np.testing.assert_array_equal(_decode_data_url(urls[0])[1], pre)
    np.testing.assert_array_equal(_decode_data_url(urls[1])[1], post)
    assert '"Open the drawer"' in srv.requests[1]["messages"][1]["content"][0]["text"]
    assert [c.kind for c in agent.calls] == ["judge", "judge"]


def test_judge_without_valid_verdict_is_unjudged_not_failure(key):
    script = [fakes.Ok("{oops"), fakes.Ok('{"reason": "x", "success": "yes"}'), fakes.Ok('["true"]')]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        agent = _agent(srv)
        res = agent.judge(_img(), _img(), "close_drawer")
    assert res.success is None and res.unjudged and not res.valid
    assert res.attempts == 3 and len(srv.requests) == 3 and len(res.attempt_latencies_s) == 3
    assert "expected an object" in res.error
    assert agent.calls[-1] == vlm.CallRecord("judge", res.latency_s, False, 3, res.error)


def test_slow_answer_past_timeout_is_retried(key):
    script = [fakes.Slow(1.0, fakes.Ok(fakes.judge_answer(False))), fakes.Ok(fakes.judge_answer(True))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        res = _agent(srv, timeout_s=0.3).judge(_img(), _img(), "stack")
    assert res.success is True and res.attempts == 2
    assert res.attempt_latencies_s[0] >= 0.3  # the first attempt waited for its timeout
    with fakes.FakeOpenAIServer(script=[fakes.Slow(1.0)] * 2, lifetime_s=20) as srv:
        res = _agent(srv, timeout_s=0.3, max_retries=1).judge(_img(), _img(), "stack")
    assert res.unjudged and res.attempts == 2 and res.error.startswith("timeout")


def test_http_5xx_then_success(key):
    script = [fakes.Fail(500), fakes.Fail(503), fakes.Ok(fakes.judge_answer(True))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        res = _agent(srv).judge(_img(), _img(), "unstack")
    assert res.success is True and res.attempts == 3 and len(srv.requests) == 3


def test_sdk_retries_honour_retry_after(key):
    # the SDK's own retry (sdk_max_retries) inside one of our attempts; retry-after-ms keeps it short
    with fakes.FakeOpenAIServer(script=[fakes.Fail(502), fakes.Ok(fakes.judge_answer(True))], retry_after_ms=10,
                                lifetime_s=20) as srv:
        res = _agent(srv, max_retries=0, sdk_max_retries=1).judge(_img(), _img(), "unstack")
    assert res.success is True and res.attempts == 1 and len(srv.requests) == 2


def test_retry_after_is_honoured_within_budget(key):
    import time

    # a 429 asking for 1 s: the next attempt waits at least that long (not the 0.01 s backoff), then succeeds
    script = [fakes.Fail(429, "rate limited", (("Retry-After", "1"),)), fakes.Ok(fakes.judge_answer(True))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        t0 = time.monotonic()
        res = _agent(srv).judge(_img(), _img(), "unstack")
        waited = time.monotonic() - t0
    assert res.success is True and res.attempts == 2 and waited >= 1.0
    # asking for longer than retry_after_max_s ends the call at once: unjudged, the reason named
    script = [fakes.Fail(429, "rate limited", (("Retry-After", "120"),)), fakes.Ok(fakes.judge_answer(True))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        res = _agent(srv, retry_after_max_s=5.0).judge(_img(), _img(), "unstack")
    assert res.unjudged and res.attempts == 1 and "Retry-After 120 s exceeds" in res.error and len(srv.requests) == 1


def test_timeout_is_wall_clock_for_a_trickled_body(key):
    # one byte every 0.05 s: each read is quick (the SDK's per-read timeout never fires), the whole body ~10 s
    with fakes.FakeOpenAIServer(script=[fakes.Trickle(0.05, fakes.judge_answer(True))], lifetime_s=30) as srv:
        res = _agent(srv, timeout_s=0.5, max_retries=0).judge(_img(), _img(), "unstack")
    assert res.unjudged and res.attempts == 1 and res.error == "timeout after 0.5 s"


def test_schema_required_fields_are_required(key):
    script = [fakes.Ok('{"success": true}'), fakes.Ok(fakes.judge_answer(True, "the cube is on the other"))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        res = _agent(srv).judge(_img(), _img(), "stack")
    assert res.success is True and res.attempts == 2 and res.reason == "the cube is on the other"
    with fakes.FakeOpenAIServer(script=[fakes.Ok('{"feasible_tasks": ["stack"]}')] * 3, lifetime_s=20) as srv:
        with pytest.raises(vlm.NeedsHuman):
            _agent(srv).select_feasible(_img())
    with pytest.raises(vlm.AnswerError, match="required field.*reason"):
        vlm.parse_judgement({"success": False})


def test_client_errors_are_not_retried_and_hangups_are(key):
    with fakes.FakeOpenAIServer(script=[fakes.Fail(400, "bad request")], lifetime_s=20) as srv:
        res = _agent(srv).judge(_img(), _img(), "hang_mug")
    assert res.unjudged and res.attempts == 1 and res.error == "HTTP 400" and len(srv.requests) == 1
    with fakes.FakeOpenAIServer(script=[fakes.Hangup(), fakes.Ok(fakes.judge_answer(False))], lifetime_s=20) as srv:
        res = _agent(srv).judge(_img(), _img(), "hang_mug")
    assert res.success is False and res.valid and res.attempts == 2


# --- configuration, key handling, images -------------------------------------------------------------------------


def test_missing_key_env_is_a_clear_error(monkeypatch):
    monkeypatch.delenv(KEY_ENV, raising=False)
    with pytest.raises(ValueError, match=KEY_ENV):
        vlm.VLMAgent(vlm.VLMConfig(model="m", base_url="http://127.0.0.1:9/v1", api_key_env=KEY_ENV))
    with pytest.raises(ValueError, match="VLMConfig.model"):
        vlm.VLMAgent(vlm.VLMConfig(model="", api_key_env=KEY_ENV))
    with pytest.raises(ValueError, match="image_format"):
        vlm.VLMAgent(vlm.VLMConfig(model="m", image_format="gif", api_key_env=KEY_ENV))


def test_key_never_logged(key, caplog):
    script = [fakes.Fail(401, "invalid api key"), fakes.Ok(fakes.selection_answer(["stack"]))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv, caplog.at_level(logging.DEBUG):
        agent = _agent(srv, sdk_max_retries=0)
        bad = agent.judge(_img(), _img(), "stack")
        good = agent.select_feasible(_img())
    assert bad.unjudged and bad.error == "HTTP 401" and good.valid
    assert srv.auth_headers[0] == f"Bearer {key}"  # it was sent...
    assert key not in caplog.text  # ...and never logged
    assert key not in repr(agent) and key not in repr(agent.config)
    assert any(r.name.startswith(("openai", "httpx")) for r in caplog.records)  # the SDK's debug logs were captured


def test_judge_rejects_unknown_task(key):
    with fakes.FakeOpenAIServer(lifetime_s=20) as srv:
        with pytest.raises(ValueError, match="unknown task 'juggle'"):
            _agent(srv).judge(_img(), _img(), "juggle")
        assert srv.requests == []


def test_encode_image_formats_and_errors():
    img = _img(100, 200)
    header, dec = _decode_data_url(vlm.encode_image(img, "jpeg", 95, max_side=50))
    assert header == "data:image/jpeg;base64" and dec.shape == (25, 50, 3)
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert vlm.encode_image(gray).startswith("data:image/png;base64,")
    with pytest.raises(ValueError, match="uint8"):
        vlm.encode_image(img.astype(np.float32))
    with pytest.raises(ValueError, match="HxWx3"):
        vlm.encode_image(np.zeros((4, 4, 4), np.uint8))


def test_parse_helpers():
    assert vlm.parse_json_answer('```json\n{"a": 1}\n```') == {"a": 1}
    for bad in (None, "", "[1]", "{'a': 1}"):
        with pytest.raises(vlm.AnswerError):
            vlm.parse_json_answer(bad)
    mask, names, dropped = vlm.parse_selection({"reasoning": "", "feasible_tasks": [
        "TAKE THE MUG OFF THE MUG TREE", "stack", "stack"]})
    assert names == ("stack", "unhang_mug") and dropped == () and mask.sum() == 2
    with pytest.raises(vlm.AnswerError, match="must be a list"):
        vlm.parse_selection({"reasoning": "", "feasible_tasks": "stack"})
    assert vlm.parse_judgement({"success": False, "reason": ""}) == (False, "")
    with pytest.raises(vlm.AnswerError, match="boolean"):
        vlm.parse_judgement({"success": 1, "reason": ""})


def test_prompts_dir_missing_file(key, tmp_path):
    (tmp_path / "judge.system.txt").write_text("x")
    with pytest.raises(FileNotFoundError, match="select_feasible.system.txt"):
        vlm.VLMAgent(vlm.VLMConfig(model="m", base_url="http://127.0.0.1:9/v1", api_key_env=KEY_ENV,
                                   prompts_dir=str(tmp_path)))


@pytest.mark.parametrize("body", ["hello, not json", '{"choices": []}', '{"weird": 1}',
                                  '{"choices": [{"message": {"content": 5}}]}', '{"choices": "x"}'])
def test_malformed_http_bodies_never_crash(key, body):
    script = [fakes.RawBody(body), fakes.Ok(fakes.judge_answer(True))]
    with fakes.FakeOpenAIServer(script=script, lifetime_s=20) as srv:
        agent = _agent(srv)
        res = agent.judge(_img(), _img(), "stack")
        assert res.success is True and res.attempts == 2
        srv.script.extend([fakes.RawBody(body)])
        res = _agent(srv, max_retries=0).judge(_img(), _img(), "stack")
    assert res.unjudged and res.error is not None
