"""The client: `PolicyClient` (openpi's `WebsocketClientPolicy` protocol, with `websockets` +
`msgpack`) and `RemoteRolloutPolicy`, a RolloutPolicy that asks a server for every chunk, so that
`eval.py policy=ws://HOST:PORT benchmark=...` runs a served policy through the same rollout code.

The request is built from the server's metadata alone: the cameras and image shape it lists, the
proprio under its state key, the instruction under its instruction key. An env image of another
size is sent as it is, with the request's resize flag set: the server resizes it as an in-process
rollout does, so served and in-process rollouts see the same pixels at any env resolution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import wire
from .server import DIAGNOSE_KEY, IMAGE_PREFIX, RESET_KEY, RESIZE_KEY, STATE_KEY


class ServerError(RuntimeError):
    """The server answered a request with an error (a text frame); the message is the server's."""


class PolicyClient:
    def __init__(self, url: str, api_key: str | None = None, open_timeout: float = 30.0):
        from websockets.sync.client import connect

        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"policy server URL must start with ws:// or wss://, got {url!r}")
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.url = url
        try:
            # proxy=None: a localhost policy server must not be routed through an HTTP proxy from the env.
            self._ws = connect(url, compression=None, max_size=None, additional_headers=headers,
                               open_timeout=open_timeout, proxy=None, ping_interval=None)
        except Exception as e:
            raise ConnectionError(f"cannot connect to the policy server at {url}: {type(e).__name__}: {e}") from e
        meta = self._ws.recv()
        if isinstance(meta, str):
            raise ServerError(f"{url} sent text instead of its metadata: {meta}")
        self.metadata: dict[str, Any] = wire.unpackb(meta)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self._ws.send(wire.packb(obs))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise ServerError(f"policy server at {self.url}: {reply}")
        return wire.unpackb(reply)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteRolloutPolicy:
    """A RolloutPolicy (evaluation/policy_api.py) served by a PolicyServer."""

    def __init__(self, url: str, api_key: str | None = None):
        from anchoralign.data.normalize import NormStats

        self.client = PolicyClient(url, api_key)
        meta = self.client.metadata
        try:
            self.action_key = meta["action"]["key"]
            self.full_chunk_size, self.action_dim = (int(x) for x in meta["action"]["shape"])
            self.observation = meta["observation"]
            self.instruction_key = meta["instruction_key"]
        except (KeyError, TypeError, ValueError) as e:
            raise ServerError(f"{url} is not an AnchorAlign policy server (metadata lacks {e})") from e
        self.chunk_size = self.full_chunk_size
        self.name = url
        self.norm_stats = NormStats.from_dict(meta["norm_stats"]) if meta.get("norm_stats") else None
        self._last: tuple[int, int | None] | None = None  # (id(obs), direction) of the last query
        self._new_episode = False  # set by reset(): the next request starts an episode
        # As the in-process policy: labels in normalised space only when the policy was trained so.
        if meta.get("label_space") == "normalized" and self.norm_stats is not None:
            self.normalize_actions = self._normalize_actions

    def reset(self) -> None:
        self._last = None
        self._new_episode = True  # the next request says so: a stateful policy reads it afresh (server.py)

    def _request(self, obs, diagnose: bool) -> dict[str, Any]:
        req: dict[str, Any] = {self.instruction_key: str(obs.instruction),
                               STATE_KEY: np.asarray(obs.proprio, dtype=np.float32), DIAGNOSE_KEY: diagnose}
        if self._new_episode:
            req[RESET_KEY] = True
            self._new_episode = False
        for key, spec in self.observation.items():
            if not key.startswith(IMAGE_PREFIX):
                continue
            cam = key[len(IMAGE_PREFIX):]
            if cam not in obs.images:
                raise KeyError(f"the env gives cameras {sorted(obs.images)}; the served policy needs {cam!r}")
            img = np.asarray(obs.images[cam])
            side = spec["shape"][0]
            if side is not None and img.shape[:2] != (side, side):
                req[RESIZE_KEY] = True  # resized on the server, as in-process (not rounded to uint8 here)
            req[key] = img
        return req

    def act_chunk(self, obs) -> np.ndarray:
        # The direction word comes with the chunk (one backbone pass on the server); diagnose(obs)
        # right after, on the same observation, reads it instead of asking again.
        out = self.client.infer(self._request(obs, diagnose=True))
        d = out.get("direction")
        self._last = (id(obs), None if d is None or int(d) < 0 else int(d))
        return np.asarray(out[self.action_key], dtype=np.float32)

    def diagnose(self, obs) -> int | None:
        if self._last is None or self._last[0] != id(obs):
            self.act_chunk(obs)
        return self._last[1]

    def _normalize_actions(self, chunk: np.ndarray) -> np.ndarray:
        return np.asarray(self.norm_stats.normalize_action(np.asarray(chunk, dtype=np.float32)))

    def close(self) -> None:
        self.client.close()


@dataclass
class RemotePolicyFactory:
    """Picklable `factory(env) -> RolloutPolicy`: each rollout worker opens its own connection."""

    url: str
    api_key: str | None = None

    @property
    def name(self) -> str:
        return self.url

    def __call__(self, env: Any) -> RemoteRolloutPolicy:
        return RemoteRolloutPolicy(self.url, self.api_key)


def is_server_url(target: Any) -> bool:
    return isinstance(target, str) and target.startswith(("ws://", "wss://"))
