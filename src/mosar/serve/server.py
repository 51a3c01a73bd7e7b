"""``mosar serve``: any MOSAR policy behind openpi's websocket protocol, so an unmodified
``openpi_client.websocket_client_policy.WebsocketClientPolicy`` drives it.

Protocol (openpi's): a websocket at ``ws://host:port``; right after the handshake the server sends one
binary frame with the metadata; then every binary frame from the client is one observation and gets
one binary reply ``{"actions": float32 (H, D), "policy_timing": {...}, "server_timing": {...}}``.
``GET /healthz`` answers 200.

Observation (the keys our envs produce): ``external`` and ``wrist`` uint8 images ``(S, S, 3)`` (the
cameras named in the metadata), ``state`` float ``(6,)``, ``prompt`` a non-empty string; optional
``noise`` float ``(H, D)`` (the x_1 the deterministic Euler sampler starts from, so a client can
reproduce an in-process run exactly) or ``noise_seed`` int. Actions are normalised end-effector
targets in [-1, 1] (see the metadata's ``action_convention``).

Errors: a bad request (not msgpack, a missing key, a wrong dtype or shape, NaN, an empty prompt) gets a
text frame ``bad request: ...`` naming the problem -- openpi's client raises it as ``RuntimeError`` --
and the connection stays open; a frame over ``max_message_bytes`` is closed by the websocket layer
(code 1009); an internal error sends the traceback and closes with 1011, as openpi's server does. No
error reaches another client: every connection has its own thread and inference is serialised."""

from __future__ import annotations

import http
import threading
import time
import traceback
from typing import Any

import numpy as np
import torch

from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from mosar.policy.act import policy_actions
from mosar.policy.checkpoint import state_digest
from mosar.suites import SUITE
from mosar.serve.wire import packb, unpackb

ACTION_CONVENTION = (
    "chunk of H normalised end-effector targets (x, y, z, yaw, gripper) in [-1, 1]; "
    "gripper -1 fully open, +1 closed; one target per control step at 15 Hz"
)


#: largest magnitude accepted in 'state' and 'noise' after the cast to float32 (the suite's states lie in
#: [-2, 2], a standard normal's draws far below this): beyond it the network's arithmetic overflows
VALUE_BOUND = 1e3


#: characters of a bad request's message sent back: the message may quote the offending input (a 3 MB prompt)
MAX_ERROR_CHARS = 500


def error_reply(e: Exception) -> str:
    """The text frame answering a bad request, cut to ``MAX_ERROR_CHARS`` characters (it never echoes megabytes)."""
    text = f"bad request: {e}"
    return text if len(text) <= MAX_ERROR_CHARS else text[:MAX_ERROR_CHARS] + f"... ({len(text):,} characters)"


def peer(conn) -> str:
    """The client's address for a log line; a socket already closed has none (``remote_address`` raises)."""
    try:
        return str(conn.remote_address)
    except OSError:
        return "(disconnected)"


class BadRequest(ValueError):
    """An observation the server refuses; its message goes back to the client."""


def _float32_in_bound(name: str, x: np.ndarray) -> np.ndarray:
    """``x`` as float32, refused when a value is non-finite or beyond ``VALUE_BOUND`` *after* the cast
    (a float64 1e300 is finite before it and inf after)."""
    with np.errstate(over="ignore", invalid="ignore"):
        y = np.asarray(x, dtype=np.float32)
    bad = ~np.isfinite(y) | (np.abs(y) > VALUE_BOUND)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise BadRequest(
            f"{name!r} must hold finite values within +-{VALUE_BOUND:g} (as float32), got {x.flat[i]!r} at "
            f"flat index {i}"
        )
    return y


def policy_metadata(policy, checkpoint: str, num_steps: int) -> dict:
    """What a client needs to know to build observations and read actions."""
    text = getattr(policy, "text", None)
    tokens = {"prompt_tokens_read": int(text.max_tokens)} if hasattr(text, "max_tokens") else {}
    first = next(iter(policy.parameters()), None)
    return {
        **tokens,
        "policy": getattr(policy, "architecture", type(policy).__name__),
        "checkpoint": str(checkpoint),
        "weights_sha256": state_digest(policy),  # what is served, not the path it was started with
        "device": str(first.device) if first is not None else "cpu",
        "chunk_horizon": int(policy.chunk_horizon),
        "action_dim": int(policy.action_dim),
        "open_loop_steps": int(getattr(policy, "open_loop_steps", policy.chunk_horizon)),  # execute, then re-plan
        "cameras": list(policy.cfg.cameras),
        "image_size": int(policy.cfg.image_size),
        "suite": str(getattr(policy.cfg, "suite", SUITE)),
        "state_dim": int(policy.cfg.state_dim),
        "num_steps": int(num_steps),
        "action_convention": ACTION_CONVENTION,
        "observation_keys": [*policy.cfg.cameras, "state", "prompt"],
        "optional_keys": ["noise", "noise_seed"],
    }


def parse_observation(obs: Any, meta: dict) -> tuple[dict, np.ndarray, str, np.ndarray | int | None]:
    """Validate one observation; returns (images, state, prompt, noise or seed or None) or raises
    ``BadRequest`` naming the bad key and value."""
    if not isinstance(obs, dict):
        raise BadRequest(f"an observation is a map of keys to values, got {type(obs).__name__}")
    s = meta["image_size"]
    images = {}
    for cam in meta["cameras"]:
        if cam not in obs:
            raise BadRequest(
                f"missing key {cam!r} (an observation needs {', '.join(meta['observation_keys'])}); "
                f"got keys {sorted(map(str, obs))}"
            )
        img = obs[cam]
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != (s, s, 3):
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise BadRequest(f"{cam!r} must be a uint8 image of shape ({s}, {s}, 3), got {got}")
        images[cam] = np.array(img)
    state = obs.get("state")
    if not isinstance(state, np.ndarray) or state.dtype.kind != "f" or state.shape != (meta["state_dim"],):
        got = f"{state.dtype} {state.shape}" if isinstance(state, np.ndarray) else repr(state)[:40]
        raise BadRequest(f"'state' must be a float array of shape ({meta['state_dim']},), got {got}")
    state = _float32_in_bound("state", state)
    prompt = obs.get("prompt")
    if not isinstance(prompt, str) or not prompt.strip():
        raise BadRequest(f"'prompt' must be a non-empty string, got {prompt!r}")
    noise: np.ndarray | int | None = None
    if "noise" in obs:
        n = obs["noise"]
        shape = (meta["chunk_horizon"], meta["action_dim"])
        if not isinstance(n, np.ndarray) or n.dtype.kind != "f" or n.shape != shape:
            got = f"{n.dtype} {n.shape}" if isinstance(n, np.ndarray) else repr(n)[:40]
            raise BadRequest(f"'noise' must be a finite float array of shape {shape}, got {got}")
        noise = np.array(_float32_in_bound("noise", n))
    elif "noise_seed" in obs:
        seed = obs["noise_seed"]
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**63:
            raise BadRequest(f"'noise_seed' must be a non-negative integer, got {seed!r}")
        noise = int(seed)
    return images, state, prompt, noise


class PolicyServer:
    """Serve ``policy`` over openpi's protocol. ``start()`` runs it in a background thread (library
    use, tests); ``serve_forever()`` blocks (the CLI). ``port=0`` picks a free port (see ``port``)."""

    def __init__(
        self,
        policy,
        checkpoint: str = "",
        host: str = "127.0.0.1",
        port: int = 8000,
        num_steps: int = 10,
        max_message_bytes: int = 4 << 20,
        seed: int = 0,
        max_connections: int = 64,
        idle_timeout: float = 300.0,
        text_cache: int = 1024,
    ) -> None:
        if max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes must be >= 1024, got {max_message_bytes}")
        if max_connections < 1 or not idle_timeout > 0 or text_cache < 0:
            raise ValueError(
                f"max_connections must be >= 1, idle_timeout > 0 and text_cache >= 0, got {max_connections}, "
                f"{idle_timeout}, {text_cache}"
            )
        self.max_connections, self.idle_timeout = int(max_connections), float(idle_timeout)
        self._open = 0  # connections being served
        self._count_lock = threading.Lock()
        if hasattr(getattr(policy, "text", None), "cache_size"):
            policy.text.cache_size = int(text_cache)  # bound the prompt-feature cache: clients may send any prompt
        self.policy = policy.eval()
        self.num_steps = num_steps
        self.metadata = policy_metadata(policy, checkpoint, num_steps)
        self._lock = threading.Lock()
        self._gen = torch.Generator().manual_seed(seed)  # noise of requests that bring none
        self._server = serve(
            self._handle, host, port, compression=None, max_size=max_message_bytes, process_request=self._http
        )
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self._server.socket.getsockname()[1])

    @property
    def uri(self) -> str:
        host = self._server.socket.getsockname()[0]
        return f"ws://{host}:{self.port}"

    def start(self) -> "PolicyServer":
        self._thread = threading.Thread(target=self._server.serve_forever, name="mosar-serve", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def stop(self) -> None:
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- protocol
    @staticmethod
    def _http(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def infer(self, obs: Any) -> dict:
        """One reply (without ``server_timing``) for one decoded observation."""
        images, state, prompt, noise = parse_observation(obs, self.metadata)
        shape = (self.metadata["chunk_horizon"], self.metadata["action_dim"])
        t0 = time.perf_counter()
        with self._lock:
            if isinstance(noise, np.ndarray):
                x1 = torch.from_numpy(noise)
            else:
                gen = torch.Generator().manual_seed(noise) if isinstance(noise, int) else self._gen
                x1 = torch.randn(shape, generator=gen)
            batch = {**{c: v[None] for c, v in images.items()}, "state": state[None]}
            actions = policy_actions(self.policy, batch, [prompt], None, self.num_steps, noise=x1[None])[0]
        if not np.isfinite(actions).all() or np.abs(actions).max() > 1.0:
            raise BadRequest(
                "the policy's actions for this observation are not finite values in [-1, 1]; check 'state' and 'noise'"
            )
        return {"actions": actions.astype(np.float32), "policy_timing": {"infer_ms": 1000 * (time.perf_counter() - t0)}}

    def _handle(self, conn) -> None:
        with self._count_lock:
            full = self._open >= self.max_connections
            if not full:
                self._open += 1
        if full:
            conn.close(code=1013, reason=f"server full ({self.max_connections} connections); retry later")
            return
        try:
            self._serve_connection(conn)
        finally:
            with self._count_lock:
                self._open -= 1

    def _serve_connection(self, conn) -> None:
        try:
            conn.send(packb(self.metadata))
        except (ConnectionClosed, OSError):  # a client that resets right after the handshake
            print(f"mosar serve: client {peer(conn)} left before the metadata was sent", flush=True)
            return
        prev_total = None
        while True:
            try:
                frame = conn.recv(timeout=self.idle_timeout)
            except TimeoutError:
                conn.close(code=1000, reason=f"idle for {self.idle_timeout:g} s")
                return
            except ConnectionClosed:
                return
            t0 = time.perf_counter()
            try:
                if isinstance(frame, str):
                    raise BadRequest("expected a binary msgpack frame, got a text frame")
                try:
                    obs = unpackb(frame)
                except Exception as e:  # noqa: BLE001 -- any decoding failure is the client's
                    raise BadRequest(f"the frame is not msgpack-numpy ({type(e).__name__}: {e})") from None
                reply = self.infer(obs)
            except BadRequest as e:
                try:
                    conn.send(error_reply(e))
                except ConnectionClosed:
                    return
                continue
            except Exception:  # noqa: BLE001 -- report to this client, keep serving the others
                try:
                    conn.send(traceback.format_exc())
                    conn.close(code=1011, reason="internal server error")
                except ConnectionClosed:
                    pass
                return
            reply["server_timing"] = {"infer_ms": 1000 * (time.perf_counter() - t0)}
            if prev_total is not None:
                reply["server_timing"]["prev_total_ms"] = prev_total
            try:
                conn.send(packb(reply))
            except ConnectionClosed:
                return
            prev_total = 1000 * (time.perf_counter() - t0)
