"""openpi websocket policy protocol: codec, client, chunking, failure cases, and wire compatibility with openpi-client.

All servers are fakes on 127.0.0.1 (tests/fakes.py); timeouts are a fraction of a second.
"""
import subprocess
import sys

import msgpack
import numpy as np
import pytest

import fakes
from findjax.adapters import msgpack_numpy, openpi
from findjax.adapters.robot import Observation

try:  # openpi-client pins numpy<2; the test environment installs it with --no-deps
    from openpi_client import msgpack_numpy as openpi_msgpack
    from openpi_client import websocket_client_policy as openpi_wcp
except Exception as err:  # noqa: BLE001 - any import failure means: no reference package here
    openpi_msgpack = openpi_wcp = None
    _OPENPI_MISSING = f"openpi_client not importable ({type(err).__name__}: {err}); pip install --no-deps openpi-client"
else:
    _OPENPI_MISSING = ""
needs_openpi = pytest.mark.skipif(openpi_wcp is None, reason=_OPENPI_MISSING or "openpi_client present")


def _obs(q0=0.0, images=None):
    q = np.arange(7, dtype=np.float64) * 0.1 + q0
    if images is None:
        images = {"exterior": np.full((224, 224, 3), 7, np.uint8), "wrist": np.full((224, 224, 3), 9, np.uint8)}
    return Observation(images=images, joint_position=q, joint_velocity=np.zeros(7), gripper=np.array([0.25]),
                       ee_pose=np.array([0.3, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]))


def _client(server, **kw):
    kw.setdefault("timeout", 1.0)
    kw.setdefault("backoff_initial_s", 0.01)
    kw.setdefault("backoff_max_s", 0.02)
    return openpi.OpenPIClient("127.0.0.1", server.port, **kw)


def _sample():
    return {
        "img": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
        "f32": np.array([[1.5, -2.0, 3.25]], dtype=np.float32),
        "i64": np.array([1, -2, 3], dtype=np.int64),
        "flags": np.array([True, False]),
        "zero_d": np.array(4.5, dtype=np.float64),
        "scalar": np.float32(0.5),
        "iscalar": np.int16(-3),
        "nested": {"list": [1, "a", np.arange(2, dtype=np.int32)], "s": "prompt"},
    }


# --- codec ------------------------------------------------------------------------------------------------------


def test_codec_wire_layout_by_hand():
    raw = msgpack.unpackb(msgpack_numpy.packb({"a": np.array([[1.0, 2.0, 3.0]], dtype="<f4"), "s": np.int16(-3)}))
    arr = raw["a"]
    assert set(arr) == {b"__ndarray__", b"data", b"dtype", b"shape"}
    assert arr[b"__ndarray__"] is True and arr[b"dtype"] == "<f4" and arr[b"shape"] == [1, 3]
    assert arr[b"data"] == b"\x00\x00\x80?\x00\x00\x00@\x00\x00@@"  # 1.0, 2.0, 3.0 as little-endian float32
    assert raw["s"] == {b"__npgeneric__": True, b"data": -3, b"dtype": "<i2"}


def test_codec_roundtrip_and_writable():
    out = msgpack_numpy.unpackb(msgpack_numpy.packb(_sample()))
    ref = _sample()
    for k in ("img", "f32", "i64", "flags", "zero_d"):
        assert out[k].dtype == ref[k].dtype and out[k].shape == ref[k].shape
        np.testing.assert_array_equal(out[k], ref[k])
    assert out["scalar"] == np.float32(0.5) and type(out["scalar"]) is np.float32
    assert type(out["iscalar"]) is np.int16 and out["iscalar"] == -3
    np.testing.assert_array_equal(out["nested"]["list"][2], np.arange(2, dtype=np.int32))
    assert out["nested"]["s"] == "prompt"
    out["img"][0, 0, 0] = 200  # decoded arrays are writable copies
    # non-contiguous input goes out in C order
    t = np.arange(6, dtype=np.int32).reshape(2, 3).T
    np.testing.assert_array_equal(msgpack_numpy.unpackb(msgpack_numpy.packb(t)), t)


def test_codec_refuses_object_arrays_and_bad_lengths():
    with pytest.raises(TypeError, match="dtype object"):
        msgpack_numpy.packb({"x": np.array([object()])})
    with pytest.raises(TypeError, match="cannot serialise"):
        msgpack_numpy.packb({"x": {1, 2}})
    bad = msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 5, b"dtype": "<f4", b"shape": [2]})
    with pytest.raises(ValueError, match="needs 8 bytes, got 5"):
        msgpack_numpy.unpackb(bad)


@needs_openpi
def test_codec_byte_identical_to_openpi():
    sample = _sample()
    assert msgpack_numpy.packb(sample) == openpi_msgpack.packb(sample)
    theirs = msgpack_numpy.unpackb(openpi_msgpack.packb(sample))
    np.testing.assert_array_equal(theirs["f32"], sample["f32"])
    ours = openpi_msgpack.unpackb(msgpack_numpy.packb(sample))
    np.testing.assert_array_equal(ours["img"], sample["img"])
    assert type(ours["scalar"]) is np.float32


# --- wire compatibility with the real openpi-client ---------------------------------------------------------------


@needs_openpi
@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_real_openpi_client_against_our_server():
    with fakes.FakeOpenPIServer(metadata={"robot": "droid", "n": 3}, api_key="k3y", lifetime_s=20) as srv:
        policy = openpi_wcp.WebsocketClientPolicy("127.0.0.1", srv.port, api_key="k3y")
        assert policy.get_server_metadata() == {"robot": "droid", "n": 3}
        req = openpi.make_request(_obs(), "Open the drawer")
        reply = policy.infer(req)
        q = np.arange(7, dtype=np.float32) * np.float32(0.1)
        assert reply["actions"].shape == (15, 8) and reply["actions"].dtype == np.float32
        np.testing.assert_allclose(reply["actions"][3, :7], q + 0.03, rtol=0, atol=1e-6)
        np.testing.assert_allclose(reply["actions"][:, 7], 0.25)
        assert reply["prompt"] == "Open the drawer"
        got = srv.requests[0]
        ext = "observation/exterior_image_1_left"
        np.testing.assert_array_equal(got[ext], req[ext])
        assert got["observation/wrist_image_left"].dtype == np.uint8
        assert srv.handshake_headers[-1].get("Authorization") == "Api-Key k3y"
        policy._ws.close()


@needs_openpi
def test_our_client_against_server_on_openpi_codec():
    with fakes.FakeOpenPIServer(codec=openpi_msgpack, metadata={"action_horizon": 15}, lifetime_s=20) as srv:
        with _client(srv) as client:
            assert client.connect() == {"action_horizon": 15}
            chunk = client.infer_chunk(_obs(1.0), "Close the drawer")
        assert chunk.shape == (15, 8)
        np.testing.assert_allclose(chunk[0, :7], np.arange(7) * 0.1 + 1.0, atol=1e-6)
        np.testing.assert_allclose(chunk[14, :7] - chunk[0, :7], 0.14, atol=1e-6)
        assert srv.requests[0]["prompt"] == "Close the drawer"
        assert srv.requests[0]["observation/joint_position"].dtype == np.float32


# --- requests, decoding, chunking --------------------------------------------------------------------------------


def test_make_request_droid_keys_and_resize_with_pad():
    img = np.full((480, 640, 3), 200, np.uint8)
    req = openpi.make_request(_obs(images={"exterior": img, "wrist": img}), "Open the drawer")
    assert set(req) == set(openpi.DROID_KEY_MAP)
    ext = req["observation/exterior_image_1_left"]
    assert ext.shape == (224, 224, 3) and ext.dtype == np.uint8
    # 640x480 -> 224x168, padded 28 rows above and below
    rows = np.flatnonzero(ext[:, 112, 0])
    assert (rows[0], rows[-1]) == (28, 28 + 168 - 1)
    assert req["observation/gripper_position"].shape == (1,)
    assert req["observation/joint_position"].shape == (7,)


def test_resize_with_pad_matches_openpi_geometry():
    pytest.importorskip("PIL")
    if openpi_wcp is None:
        pytest.skip(_OPENPI_MISSING)
    from openpi_client import image_tools

    for h, w in ((480, 640), (720, 1280), (100, 50), (224, 300)):
        img = np.full((h, w, 3), 255, np.uint8)
        ours = openpi.resize_with_pad(img, 224, 224)
        theirs = image_tools.resize_with_pad(img, 224, 224)
        np.testing.assert_array_equal(ours > 0, theirs > 0, err_msg=f"padding differs for {h}x{w}")


def test_make_request_rejects_bad_fields():
    with pytest.raises(ValueError, match="no image 'wrist'"):
        openpi.make_request(_obs(images={"exterior": np.zeros((224, 224, 3), np.uint8)}), "x")
    with pytest.raises(ValueError, match="exterior_image_1_left.*uint8"):
        openpi.make_request(_obs(images={"exterior": np.zeros((224, 224, 3)), "wrist": np.zeros((224, 224, 3))}), "x")
    bad = _obs()._replace(joint_position=np.array([0, 1, 2, np.nan, 4, 5, 6.0]))
    with pytest.raises(ValueError, match="joint_position.*not finite"):
        openpi.make_request(bad, "x")
    with pytest.raises(ValueError, match="prompt"):
        openpi.make_request(_obs(), "")
    with pytest.raises(ValueError, match="unknown source"):
        openpi.make_request(_obs(), "x", {"observation/state": "torques"})


def test_decode_actions_validation():
    np.testing.assert_array_equal(openpi.decode_actions({"actions": np.ones(8)}), np.ones((1, 8)))
    with pytest.raises(openpi.PolicyProtocolError, match="no 'actions'"):
        openpi.decode_actions({"action": np.ones((15, 8))})
    with pytest.raises(openpi.PolicyProtocolError, match=r"shape \(15, 7\)"):
        openpi.decode_actions({"actions": np.ones((15, 7))})
    with pytest.raises(openpi.PolicyProtocolError, match="non-finite"):
        openpi.decode_actions({"actions": np.full((15, 8), np.inf)})


def test_chunked_policy_requeries_after_open_loop_horizon():
    with fakes.FakeOpenPIServer(lifetime_s=20) as srv, _client(srv, open_loop_horizon=8) as client:
        policy = client.chunked()
        acts = [policy(_obs(), "Open the drawer") for _ in range(20)]
        assert policy.n_queries == 3 and len(srv.requests) == 3  # steps 0, 8, 16
        base = np.arange(7) * 0.1
        for t, a in enumerate(acts):  # action t is row t % 8 of its chunk: q + 0.01 * (t % 8)
            np.testing.assert_allclose(a[:7], base + 0.01 * (t % 8), atol=1e-6)
        policy(_obs(), "Close the drawer")  # a new prompt re-queries at once
        assert policy.n_queries == 4 and srv.requests[-1]["prompt"] == "Close the drawer"
        long = client.chunked(open_loop_horizon=40)  # longer than the chunk: re-query when it runs out
        for _ in range(16):
            long(_obs(), "Open the drawer")
        assert long.n_queries == 2
        long.reset()
        long(_obs(), "Open the drawer")
        assert long.n_queries == 3


def test_client_rejects_bad_config():
    with pytest.raises(ValueError, match="action_convention"):
        openpi.OpenPIClient(action_convention="torque")
    with pytest.raises(ValueError, match="open_loop_horizon"):
        openpi.OpenPIClient(open_loop_horizon=0)
    assert "k3y" not in repr(openpi.OpenPIClient(api_key="k3y"))


def test_ee_pose_convention_passes_chunks_through():
    def ee_policy(obs):
        chunk = np.tile(np.array([0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0], np.float32), (10, 1))
        return {"actions": chunk}

    key_map = {"observation/image": "images.exterior", "observation/state": "ee_pose", "prompt": "prompt"}
    with fakes.FakeOpenPIServer(ee_policy, lifetime_s=20) as srv, \
            _client(srv, key_map=key_map, action_convention="ee_pose", open_loop_horizon=5) as client:
        policy = client.chunked()
        a = policy(_obs(), "Open the drawer")
        assert policy.action_convention == "ee_pose"
        np.testing.assert_allclose(a, [0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0], atol=1e-6)
        assert set(srv.requests[0]) == set(key_map)
        np.testing.assert_allclose(srv.requests[0]["observation/state"], [0.3, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0])


# --- failure cases -------------------------------------------------------------------------------------------------


def test_dropped_connection_mid_episode_reconnects_and_resends():
    with fakes.FakeOpenPIServer(script=[fakes.Ok(), fakes.Hangup()], lifetime_s=20) as srv, \
            _client(srv, open_loop_horizon=4) as client:
        policy = client.chunked()
        acts = [policy(_obs(), "Open the drawer") for _ in range(8)]  # the 2nd query meets the hang-up
        assert client.n_connects == 2 and srv.n_connections == 2
        assert len(srv.requests) == 3  # ok, lost, re-sent
        np.testing.assert_allclose(acts[5][:7], np.arange(7) * 0.1 + 0.01, atol=1e-6)


def test_dropped_connection_without_retries_raises_then_recovers():
    with fakes.FakeOpenPIServer(script=[fakes.Hangup()], lifetime_s=20) as srv, _client(srv, max_retries=0) as client:
        with pytest.raises(openpi.PolicyServerLost, match="lost"):
            client.infer_chunk(_obs(), "Open the drawer")
        assert not client.connected
        assert client.infer_chunk(_obs(), "Open the drawer").shape == (15, 8)


def test_slow_reply_times_out_and_late_reply_is_never_used():
    with fakes.FakeOpenPIServer(script=[fakes.Slow(0.8)], lifetime_s=20) as srv, \
            _client(srv, timeout=0.3, max_retries=0) as client:
        with pytest.raises(openpi.PolicyTimeout):
            client.infer_chunk(_obs(q0=5.0), "Open the drawer")
        chunk = client.infer_chunk(_obs(q0=-1.0), "Open the drawer")  # fresh connection: our own answer
        np.testing.assert_allclose(chunk[0, :7], np.arange(7) * 0.1 - 1.0, atol=1e-6)
        assert client.n_connects == 2
    with fakes.FakeOpenPIServer(script=[fakes.Slow(0.8)], lifetime_s=20) as srv, \
            _client(srv, timeout=0.3, max_retries=1) as client:
        chunk = client.infer_chunk(_obs(q0=2.0), "Open the drawer")  # retried once on a new connection
        np.testing.assert_allclose(chunk[0, :7], np.arange(7) * 0.1 + 2.0, atol=1e-6)


def test_text_frame_is_a_server_error():
    with fakes.FakeOpenPIServer(script=[fakes.Fail(text="Traceback: KeyError 'observation/state'")],
                                lifetime_s=20) as srv, _client(srv) as client:
        with pytest.raises(openpi.PolicyServerError, match="KeyError") as info:
            client.infer(openpi.make_request(_obs(), "x"))
        assert info.value.text == "Traceback: KeyError 'observation/state'"
        assert len(srv.requests) == 1  # not retried
        assert client.infer_chunk(_obs(), "x").shape == (15, 8)  # the next request reconnects


def test_server_down_then_back_and_server_gone():
    with fakes.FakeOpenPIServer(refuse_handshakes=2, lifetime_s=20) as srv, _client(srv) as client:
        assert client.connect()["policy"] == "fake-pi05-droid"
        assert len(srv.handshake_headers) == 3
    with fakes.FakeOpenPIServer(refuse_handshakes=10, lifetime_s=20) as srv, \
            _client(srv, reconnect_attempts=3) as client:
        with pytest.raises(openpi.PolicyServerLost, match="after 3 attempts"):
            client.connect()
    srv = fakes.FakeOpenPIServer(lifetime_s=20)
    client = _client(srv, reconnect_attempts=2)
    client.connect()
    srv.stop()  # the server goes away for good
    with pytest.raises(openpi.PolicyServerLost):
        client.infer_chunk(_obs(), "Open the drawer")


def test_api_key_rejected_and_accepted():
    with fakes.FakeOpenPIServer(api_key="s3cret", lifetime_s=20) as srv:
        with pytest.raises(openpi.PolicyAuthError, match="401"):
            _client(srv).connect()
        with pytest.raises(openpi.PolicyAuthError):
            _client(srv, api_key="wrong").connect()
        with _client(srv, api_key="s3cret") as client:
            assert client.infer_chunk(_obs(), "x").shape == (15, 8)
        assert srv.handshake_headers[-1]["Authorization"] == "Api-Key s3cret"


def test_invalid_reply_is_a_protocol_error():
    replies = iter([{"actions": np.ones((15, 7), np.float32)}, {"actions": np.full((15, 8), np.nan, np.float32)}])
    with fakes.FakeOpenPIServer(lambda obs: next(replies), lifetime_s=20) as srv, _client(srv) as client:
        with pytest.raises(openpi.PolicyProtocolError, match="shape"):
            client.infer_chunk(_obs(), "x")
        with pytest.raises(openpi.PolicyProtocolError, match="non-finite"):
            client.infer_chunk(_obs(), "x")


def test_adapters_import_lazily():
    code = (
        "import sys, findjax\n"
        "assert 'findjax.adapters' not in sys.modules\n"
        "import findjax.adapters.openpi, findjax.adapters.vlm, findjax.adapters.robot\n"
        "heavy = [m for m in ('websockets', 'openai', 'cv2', 'jax', 'franky') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_undecodable_reply_is_a_protocol_error():
    import msgpack as _mp

    script = [fakes.RawBody(b"\xc1 not msgpack"), fakes.RawBody(_mp.packb([1, 2]))]
    with fakes.FakeOpenPIServer(script=script, lifetime_s=20) as srv, _client(srv) as client:
        with pytest.raises(openpi.PolicyProtocolError, match="not valid msgpack"):
            client.infer_chunk(_obs(), "x")
        with pytest.raises(openpi.PolicyProtocolError, match="expected a dict"):
            client.infer_chunk(_obs(), "x")
        assert client.infer_chunk(_obs(), "x").shape == (15, 8)  # and the client goes on
