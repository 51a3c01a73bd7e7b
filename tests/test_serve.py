"""`mosar serve`: an unmodified openpi client drives a MOSAR policy over openpi's websocket protocol;
bad requests are answered and the server survives; remote evaluation scores what in-process scores."""

import threading
import urllib.request

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from openpi_client import msgpack_numpy as openpi_wire
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from mosar.policy.act import policy_actions
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig
from mosar.serve import PolicyServer, RemotePolicy
from mosar.serve.wire import packb, unpackb

CFG = BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return BuiltinVLA(CFG).eval()


@pytest.fixture(scope="module")
def server(policy):
    with PolicyServer(policy, "tiny", port=0, num_steps=3, max_message_bytes=64 << 10) as s:
        yield s


def _obs(seed=0, prompt="put the red bottle in the crate"):
    r = np.random.default_rng(seed)
    return {
        "external": r.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "wrist": r.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "state": r.normal(size=6).astype(np.float32),
        "prompt": prompt,
    }


def _local(policy, obs, noise):
    batch = {k: obs[k][None] for k in ("external", "wrist", "state")}
    return policy_actions(policy, batch, [obs["prompt"]], None, 3, noise=torch.from_numpy(noise)[None])[0]


def test_wire_format_is_openpis_both_ways():
    msg = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(7), "c": {"d": [1, "x", np.uint8(3)]}}
    for pack, unpack in ((packb, openpi_wire.unpackb), (openpi_wire.packb, unpackb)):
        out = unpack(pack(msg))
        np.testing.assert_array_equal(out["a"], msg["a"])
        assert out["a"].dtype == np.float32 and out["b"] == 7 and out["b"].dtype == np.int64
        assert out["c"]["d"][:2] == [1, "x"] and out["c"]["d"][2].dtype == np.uint8
    with pytest.raises(ValueError, match="dtype"):
        packb({"x": np.array([object()])})
    forged = msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]})
    with pytest.raises(ValueError, match="refused"):
        unpackb(forged)


def test_openpi_client_gets_metadata_and_the_in_process_actions(server, policy):
    client = WebsocketClientPolicy("127.0.0.1", server.port)
    meta = client.get_server_metadata()
    assert (meta["chunk_horizon"], meta["action_dim"], meta["image_size"], meta["num_steps"]) == (4, 5, 32, 3)
    assert meta["cameras"] == ["external", "wrist"] and "normalised" in meta["action_convention"]
    obs = _obs()
    noise = np.random.default_rng(1).normal(size=(4, 5)).astype(np.float32)
    reply = client.infer({**obs, "noise": noise})
    assert reply["actions"].shape == (4, 5) and reply["actions"].dtype == np.float32
    np.testing.assert_allclose(reply["actions"], _local(policy, obs, noise), atol=1e-6)
    assert "infer_ms" in reply["server_timing"] and "infer_ms" in reply["policy_timing"]
    a = client.infer({**obs, "noise_seed": 5})["actions"]
    b = client.infer({**obs, "noise_seed": 5})["actions"]
    c = client.infer({**obs, "noise_seed": 6})["actions"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert "server_timing" in client.infer(obs)  # no noise given: the server draws its own
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as r:
        assert r.status == 200


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda o: o.pop("wrist"), "missing key 'wrist'"),
        (lambda o: o.__setitem__("external", o["external"].astype(np.float32)), "'external' must be a uint8 image"),
        (lambda o: o.__setitem__("external", o["external"][:16]), r"shape \(32, 32, 3\)"),
        (lambda o: o.__setitem__("state", np.full(6, np.nan, np.float32)), "'state' must hold finite values"),
        (
            lambda o: o.__setitem__("state", np.full(6, 1e30, np.float32)),
            r"'state' must hold finite values within \+-1000",
        ),
        (lambda o: o.__setitem__("state", np.full(6, 1e300, np.float64)), r"'state' must hold finite values.*1e\+300"),
        (lambda o: o.__setitem__("noise", np.full((4, 5), 3e38, np.float32)), "'noise' must hold finite values"),
        (lambda o: o.__setitem__("state", np.zeros(7, np.float32)), r"'state' must be a float array of shape \(6,\)"),
        (lambda o: o.__setitem__("prompt", "  "), "'prompt' must be a non-empty string"),
        (lambda o: o.__setitem__("noise", np.zeros((3, 5), np.float32)), "'noise' must be"),
        (lambda o: o.__setitem__("noise_seed", -1), "'noise_seed' must be"),
    ],
)
def test_a_bad_observation_gets_a_clear_error_and_the_connection_keeps_serving(server, change, message):
    client = WebsocketClientPolicy("127.0.0.1", server.port)
    obs = _obs()
    change(obs)
    with pytest.raises(RuntimeError, match=message):
        client.infer(obs)
    assert client.infer(_obs())["actions"].shape == (4, 5)  # same connection, next request served


_FLOATS = st.sampled_from([np.float16, np.float32, np.float64])
_ARRAYS = st.one_of(
    hnp.arrays(
        _FLOATS,
        hnp.array_shapes(min_dims=0, max_dims=3, max_side=7),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=16),
    ),
    hnp.arrays(
        st.sampled_from([np.float64]),
        st.sampled_from([(6,), (4, 5)]),
        elements=st.sampled_from([0.0, 1.0, -3.0, 1e3, 1e4, 1e30, 1e300, -1e300, 3e38, np.nan, np.inf]),
    ),
    hnp.arrays(st.sampled_from([np.uint8, np.int64, np.bool_]), st.sampled_from([(6,), (32, 32, 3), (4, 5)])),
)
_INTS = st.integers(-(2**63), 2**64 - 1)  # what msgpack can carry
_VALUES = st.one_of(
    _ARRAYS,
    st.none(),
    _INTS,
    st.text(max_size=20),
    st.floats(),
    st.lists(_INTS, max_size=4),
    st.dictionaries(st.text(max_size=4), _INTS, max_size=3),
)


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_observations_get_finite_actions_or_a_bad_request_and_the_next_one_is_served(server, data):
    """Property: whatever the dtypes, shapes, magnitudes, nesting or missing keys, a reply is either
    finite actions in [-1, 1] of shape (H, D) or ``bad request: ...``, and the next good request is answered."""
    obs = _obs()
    for key in data.draw(
        st.lists(
            st.sampled_from(["external", "wrist", "state", "prompt", "noise", "noise_seed", "extra"]),
            max_size=3,
            unique=True,
        )
    ):
        if data.draw(st.booleans()):
            obs.pop(key, None)
        else:
            obs[key] = data.draw(_VALUES)
    with connect(server.uri, max_size=None) as ws:
        unpackb(ws.recv())
        ws.send(packb(obs))
        reply = ws.recv()
        if isinstance(reply, str):
            assert reply.startswith("bad request: "), reply[:200]
        else:
            a = unpackb(reply)["actions"]
            assert a.shape == (4, 5) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
        ws.send(packb(_obs(1)))
        assert unpackb(ws.recv())["actions"].shape == (4, 5)


def test_connections_are_capped_idle_clients_dropped_and_the_text_cache_bounded(policy):
    with PolicyServer(policy, "tiny", port=0, num_steps=3, max_connections=2, idle_timeout=1.0, text_cache=3) as s:
        a, b = connect(s.uri, max_size=None), connect(s.uri, max_size=None)
        unpackb(a.recv()), unpackb(b.recv())
        with connect(s.uri, max_size=None) as c, pytest.raises(ConnectionClosed) as err:
            c.recv(timeout=10)
        assert err.value.rcvd.code == 1013  # the third is refused while two are served
        with pytest.raises(ConnectionClosed) as err:
            a.recv(timeout=10)  # silent for longer than the idle timeout
        assert err.value.rcvd.code == 1000 and "idle" in err.value.rcvd.reason
        b.close()
        a.close()
        client = WebsocketClientPolicy("127.0.0.1", s.port)
        assert client.get_server_metadata()["prompt_tokens_read"] == CFG.max_text_tokens
        for i in range(6):
            client.infer(_obs(prompt=f"prompt number {i} " + "x" * 300_000))  # long prompts: cut before tokenising
        assert len(policy.text._cache) <= 3 and all(len(k) <= 64 * CFG.max_text_tokens for k in policy.text._cache)


def test_garbage_frames_and_oversized_frames_do_not_take_the_server_down(server):
    with connect(server.uri, max_size=None) as ws:
        unpackb(ws.recv())
        ws.send(b"\xc1\xc1 not msgpack")
        assert ws.recv().startswith("bad request: the frame is not msgpack")
        ws.send("a text frame")
        assert "expected a binary msgpack frame" in ws.recv()
        ws.send(packb([1, 2, 3]))
        assert "map of keys" in ws.recv()
        ws.send(
            packb({**_obs(), "prompt": b"x" * 40_000})
        )  # a bytes prompt is quoted in the error: capped (issue 45, 10)
        reply = ws.recv()
        assert reply.startswith("bad request: 'prompt' must be") and len(reply) < 600 and "characters)" in reply
    with connect(server.uri, max_size=None) as ws:
        unpackb(ws.recv())
        ws.send(b"\x00" * (65 << 10))  # over this server's 64 KiB limit
        with pytest.raises(ConnectionClosed) as err:
            ws.recv()
        assert err.value.rcvd.code == 1009
    assert WebsocketClientPolicy("127.0.0.1", server.port).infer(_obs())["actions"].shape == (4, 5)


def test_eight_concurrent_clients_each_get_their_own_answer(server, policy):
    results, errors = {}, []

    def work(i):
        try:
            client = WebsocketClientPolicy("127.0.0.1", server.port)
            noise = np.random.default_rng(100 + i).normal(size=(4, 5)).astype(np.float32)
            for _ in range(3):
                results[i] = (client.infer({**_obs(i), "noise": noise})["actions"], noise)
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors and len(results) == 8
    for i, (actions, noise) in results.items():
        np.testing.assert_allclose(actions, _local(policy, _obs(i), noise), atol=1e-6)


def test_remote_evaluation_scores_what_in_process_evaluation_scores(policy, tmp_path):
    from mosar.eval.run import evaluate
    from mosar.eval.summary import read_episodes
    from mosar.policy.checkpoint import save_policy

    ckpt = save_policy(tmp_path / "tiny", policy)
    kw = dict(
        protocols=("teacher",),
        trials=2,
        tasks=("MustardInRightBin",),
        workers=1,
        progress=False,
        num_steps=3,
        time_limit=12,
    )
    evaluate(str(ckpt), out=str(tmp_path / "local"), **kw)
    with PolicyServer(policy, str(ckpt), port=0, num_steps=3) as s:
        evaluate("", out=str(tmp_path / "remote"), server=s.uri, **kw)
        remote_policy = RemotePolicy(s.uri)
        obs = [_obs(i) for i in range(3)]
        batch = {k: np.stack([o[k] for o in obs]) for k in ("external", "wrist", "state")}
        prompts = ["put the red bottle in the crate", "stack the bowls", "put the mustard in the right bin"]
        gens = lambda: [torch.Generator().manual_seed(i) for i in range(3)]  # noqa: E731
        np.testing.assert_allclose(
            policy_actions(remote_policy, batch, prompts, gens(), 3),
            policy_actions(policy, batch, prompts, gens(), 3),
            atol=1e-6,
        )
        remote_policy.close()
    local, remote = (
        read_episodes(tmp_path / "local" / "episodes.csv"),
        read_episodes(tmp_path / "remote" / "episodes.csv"),
    )
    assert len(local) == 2 and [(r["steps"], r["outcome"], r["success"]) for r in local] == [
        (r["steps"], r["outcome"], r["success"]) for r in remote
    ]
    with pytest.raises(ConnectionError, match="no policy server"):
        evaluate("", out=str(tmp_path / "none"), server="ws://127.0.0.1:1", **kw)


def test_a_server_evaluation_is_keyed_on_the_weights_served_not_the_path(policy, tmp_path):
    """Serve a policy, evaluate into OUT; serve other weights under the same checkpoint string: the evaluation into
    the same OUT is refused (issue 45, case 1), and the metadata names the weights' hash and the device."""
    import copy

    from mosar.eval.run import evaluate

    kw = dict(
        protocols=("teacher",),
        trials=1,
        tasks=("MustardInRightBin",),
        workers=1,
        progress=False,
        num_steps=3,
        time_limit=4,
    )
    out = str(tmp_path / "remote")
    with PolicyServer(policy, "run/latest", port=0, num_steps=3) as s:
        meta = s.metadata
        evaluate("", out=out, server=s.uri, **kw)
    assert len(meta["weights_sha256"]) == 64 and meta["device"] == "cpu"
    other = copy.deepcopy(policy)
    with torch.no_grad():
        next(p for p in other.parameters() if p.requires_grad).add_(1e-3)
    with PolicyServer(other, "run/latest", port=0, num_steps=3) as s:
        assert s.metadata["weights_sha256"] != meta["weights_sha256"]
        with pytest.raises(ValueError, match="holds episodes of another evaluation"):
            evaluate("", out=out, server=s.uri, **{**kw, "trials": 2})
    with PolicyServer(copy.deepcopy(policy), "run/latest", port=0, num_steps=3) as s:
        assert s.metadata["weights_sha256"] == meta["weights_sha256"], "the same weights: the same identity"


def test_the_peer_of_a_closed_socket_is_named_not_raised():
    from mosar.serve.server import peer

    class Closed:
        @property
        def remote_address(self):
            raise OSError(107, "Transport endpoint is not connected")

    class Open:
        remote_address = ("127.0.0.1", 5)

    assert peer(Closed()) == "(disconnected)" and peer(Open()) == "('127.0.0.1', 5)"
