"""A policy on the other end of openpi's websocket protocol, usable wherever MOSAR evaluates a
policy (``mosar eval --server ws://HOST:PORT``). Each observation travels with the x_1 the evaluation
drew for it (``noise``), so a MOSAR server scores exactly what the in-process policy scores; a server
that ignores the key samples its own."""

from __future__ import annotations

from contextlib import ExitStack
from types import SimpleNamespace

from mosar.suites import LEGACY_SUITE

import numpy as np
from websockets.sync.client import connect

from mosar.serve.wire import packb, unpackb


class RemotePolicy:
    is_remote = True

    def __init__(self, uri: str, open_timeout: float = 30.0, send_noise: bool = True) -> None:
        if not uri.startswith(("ws://", "wss://")):
            raise ValueError(f"server address must start with ws:// or wss://, got {uri!r}")
        self.uri = uri
        self._stack = ExitStack()
        try:
            self._ws = self._stack.enter_context(
                connect(uri, compression=None, max_size=None, open_timeout=open_timeout)
            )
        except (OSError, TimeoutError) as e:
            raise ConnectionError(f"no policy server at {uri} ({e})") from None
        self.metadata = unpackb(self._ws.recv())
        missing = [k for k in ("chunk_horizon", "action_dim", "cameras", "image_size") if k not in self.metadata]
        if missing:
            raise ValueError(f"server {uri} sent metadata without {missing}: {self.metadata!r}")
        self.chunk_horizon = int(self.metadata["chunk_horizon"])
        self.action_dim = int(self.metadata["action_dim"])
        self.open_loop_steps = int(self.metadata.get("open_loop_steps", self.chunk_horizon))
        self.cfg = SimpleNamespace(
            cameras=tuple(self.metadata["cameras"]),
            image_size=int(self.metadata["image_size"]),
            suite=str(self.metadata.get("suite", LEGACY_SUITE)),
        )
        self.send_noise = send_noise

    def eval(self) -> "RemotePolicy":
        return self

    def remote_actions(self, obs: dict, prompts: list[str], noise: np.ndarray) -> np.ndarray:
        """Action chunks ``(B, H, D)``: one request per env, in order."""
        out = []
        for i, prompt in enumerate(prompts):
            req = {k: np.ascontiguousarray(v[i]) for k, v in obs.items()}
            req["prompt"] = prompt
            if self.send_noise:
                req["noise"] = np.ascontiguousarray(noise[i], dtype=np.float32)
            self._ws.send(packb(req))
            reply = self._ws.recv()
            if isinstance(reply, str):
                raise RuntimeError(f"policy server {self.uri} refused a request:\n{reply}")
            actions = np.asarray(unpackb(reply)["actions"], dtype=np.float64)
            if actions.shape != (self.chunk_horizon, self.action_dim):
                raise ValueError(
                    f"server {self.uri} returned actions of shape {actions.shape}, expected "
                    f"({self.chunk_horizon}, {self.action_dim})"
                )
            out.append(np.clip(actions, -1.0, 1.0))
        return np.stack(out)

    def close(self) -> None:
        self._stack.close()
