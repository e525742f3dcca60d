"""`python serve.py policy=PATH port=8000`: a policy behind a websocket, as openpi serves one.

Protocol (openpi's `WebsocketPolicyServer`, which `openpi-client` speaks):
- on connect the server sends its metadata (one msgpack frame, `serving.wire`);
- then each binary frame from the client is one observation dict and is answered by one frame:
  the action dict ``{"actions": float32 [K, 7], "server_timing": {"infer_ms": ..}}`` (plus
  ``"direction"``, the language head's direction-word id, when the request sets
  ``"anchoralign/diagnose": True``);
- a request that cannot be served is answered by a *text* frame naming the problem (openpi's client
  raises it as RuntimeError). Unlike openpi, which closes the connection after any error, the
  connection stays open: the next request on it is served;
- a policy that reads its target locator on the episode's first observation (metadata
  ``"episode_state": true``; models/grounding.py, ``read_at: first``) keeps that reading, and
  the wrist refinement's latest answer (``refine_camera``), per connection: a request with ``"anchoralign/reset": True`` starts a new episode (that observation
  is read), as does a connection's first request. The package's client sends it after `reset()`;
  another client must send it at each episode start, or open a new connection per episode;
- ``Authorization: Api-Key <key>`` is required when a key is configured (401 otherwise), and
  ``GET /healthz`` answers 200.

The observation is what the metadata's ``observation`` section lists: one uint8 [H, W, 3] image per
camera under ``observation/images/<camera>``, the float [8] proprio under ``observation/state`` and
the instruction string under ``prompt``; extra keys are ignored. An image of another size is an
error unless the request sets ``"anchoralign/resize": True``: then the server resizes it exactly as an
in-process rollout does (float, antialiased bilinear), so a served rollout sees the same pixels as
an in-process one at any env resolution (the package's client sets it). Requests are checked in the event
loop, before any compute; inference runs on one worker thread, one request at a time, so a slow
or bad client never blocks the others' handshakes, errors or queued requests.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from . import wire

log = logging.getLogger(__name__)

STATE_KEY = "observation/state"
IMAGE_PREFIX = "observation/images/"
PROMPT_KEY = "prompt"
ACTIONS_KEY = "actions"
DIAGNOSE_KEY = "anchoralign/diagnose"
RESIZE_KEY = "anchoralign/resize"
RESET_KEY = "anchoralign/reset"
PROTOCOL = "openpi-websocket-msgpack"
DEFAULT_MAX_MESSAGE_BYTES = 8 * 2 ** 20
# A frame above this many times the limit is not read at all: websockets closes the connection with
# 1009 (message too big). Between the limit and this cap the frame is read and refused in a text
# reply, and the connection stays open.
HARD_CAP_FACTOR = 4


class RequestError(ValueError):
    """An observation that does not match the metadata; its text is the error reply."""


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"  # localhost unless asked: a policy server is not for the open network by default
    port: int = 8000  # 0 = any free port (tests, benchmarks)
    api_key: str | None = None
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES

    def __post_init__(self) -> None:
        if not 0 <= int(self.port) <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if int(self.max_message_bytes) < 1024:
            raise ValueError(f"max_message_bytes must be >= 1024, got {self.max_message_bytes}")
        if self.api_key is not None and not str(self.api_key).strip():
            raise ValueError("api_key is empty: give a key, or null for no authentication")
        self.port, self.max_message_bytes = int(self.port), int(self.max_message_bytes)


def policy_metadata(rollout, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """What a client needs to build a valid request and read the reply, from the policy alone."""
    from anchoralign.objectives.labels import DIRECTION_WORDS

    size = rollout.image_size
    obs = {f"{IMAGE_PREFIX}{c}": {"shape": [size, size, 3] if size else [None, None, 3], "dtype": "uint8"}
           for c in rollout.cameras}
    obs[STATE_KEY] = {"shape": [int(rollout.norm_stats.proprio_q01.shape[0])], "dtype": "float32"}
    return {
        "server": "anchoralign", "protocol": PROTOCOL, "policy": str(rollout.name),
        "observation": obs, "instruction_key": PROMPT_KEY,
        "action": {"key": ACTIONS_KEY, "shape": [int(rollout.full_chunk_size), int(rollout.action_dim)],
                   "dtype": "float32",
                   "convention": "[dx, dy, dz, droll, dpitch, dyaw, gripper], de-normalised; gripper 1 = closed"},
        "diagnose_key": DIAGNOSE_KEY, "direction_words": list(DIRECTION_WORDS),
        "resize_key": RESIZE_KEY,  # true: images of any [H, W, 3] size are resized by the server as in-process
        # true: the policy keeps a reading per episode; send reset_key: true with each episode's first request
        "episode_state": bool(getattr(rollout, "latch_grounding", False)), "reset_key": RESET_KEY,
        "label_space": str(rollout.meta.get("label_space", "raw")), "norm_stats": rollout.norm_stats.to_dict(),
        "max_message_bytes": int(max_message_bytes),
    }


@dataclass
class _Observation:  # what VLARolloutPolicy reads (the sim's Observation has the same fields)
    images: dict[str, np.ndarray]
    proprio: np.ndarray
    instruction: str


def parse_request(msg: Any, metadata: dict[str, Any]) -> tuple[_Observation, bool]:
    """A decoded frame -> (observation, diagnose?), or RequestError naming the first problem."""
    if not isinstance(msg, dict):
        raise RequestError(f"a request is one msgpack map (observation key -> value), got {type(msg).__name__}")
    spec = metadata["observation"]
    resize = msg.get(RESIZE_KEY, False)
    if not isinstance(resize, bool):
        raise RequestError(f"{RESIZE_KEY} must be true or false, got {resize!r:.40}")
    missing = [k for k in [*spec, PROMPT_KEY] if k not in msg]
    if missing:
        raise RequestError(f"the observation lacks {missing}; the policy expects {sorted([*spec, PROMPT_KEY])} "
                           "(see the server metadata's 'observation' and 'instruction_key')")
    images = {}
    for key, want in spec.items():
        v = msg[key]
        if not isinstance(v, np.ndarray):
            raise RequestError(f"{key} must be a numpy array (msgpack-numpy), got {type(v).__name__}")
        shape = [s for s in want["shape"]]
        ok_shape = v.ndim == len(shape) and all(w is None or int(w) == int(g) for w, g in zip(shape, v.shape))
        if key == STATE_KEY:
            if not ok_shape:
                raise RequestError(f"{key} has shape {list(v.shape)}, expected {shape}")
            if v.dtype.kind != "f":
                raise RequestError(f"{key} has dtype {v.dtype}, expected a float array ({want['dtype']})")
            if not np.isfinite(v).all():
                raise RequestError(f"{key} contains NaN or inf at index {int(np.flatnonzero(~np.isfinite(v))[0])}")
            continue
        if v.dtype != np.uint8:
            raise RequestError(f"{key} has dtype {v.dtype}, expected uint8 [H, W, 3] in 0..255")
        if resize and v.ndim == 3 and v.shape[2] == 3 and min(v.shape[:2]) > 0:
            ok_shape = True  # the policy's own resize (VLARolloutPolicy) brings it to the trained size
        if not ok_shape:
            raise RequestError(f"{key} has shape {list(v.shape)}, expected {shape} (uint8 HWC)")
        images[key[len(IMAGE_PREFIX):]] = np.array(v)  # a writable copy: the frame's buffer is read-only
    prompt = msg[PROMPT_KEY]
    if not isinstance(prompt, str) or not prompt.strip():
        raise RequestError(f"{PROMPT_KEY} must be a non-empty string, got {prompt!r:.60}")
    diagnose = msg.get(DIAGNOSE_KEY, False)
    if not isinstance(diagnose, bool):
        raise RequestError(f"{DIAGNOSE_KEY} must be true or false, got {diagnose!r:.40}")
    if not isinstance(msg.get(RESET_KEY, False), bool):
        raise RequestError(f"{RESET_KEY} must be true or false, got {msg.get(RESET_KEY)!r:.40}")
    return _Observation(images, np.asarray(msg[STATE_KEY], dtype=np.float32), prompt), diagnose


class PolicyServer:
    def __init__(self, rollout, config: ServerConfig | None = None):
        self.rollout = rollout
        self.config = config or ServerConfig()
        self.metadata = policy_metadata(rollout, self.config.max_message_bytes)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self.port: int | None = None
        self.served = 0  # answered requests (all connections)
        self.errors = 0  # error replies

    # --- one request ------------------------------------------------------------------------
    def infer(self, obs: _Observation, diagnose: bool, episode: dict | None = None) -> dict[str, Any]:
        """`episode`: the connection's episode state ({} at an episode's start), read and written back
        around the rollout's own (one request at a time: the single worker thread)."""
        t0 = time.perf_counter()
        stateful = episode is not None and self.metadata.get("episode_state")
        if stateful:
            self.rollout.episode_grounding = episode.get("grounding")
            self.rollout.episode_answer = episode.get("answer")
        if diagnose:
            chunk, word = self.rollout.act_and_diagnose(obs)
        else:
            chunk, word = self.rollout.act_chunk(obs), None
        if stateful:
            episode["grounding"] = self.rollout.episode_grounding
            episode["answer"] = self.rollout.episode_answer
        out: dict[str, Any] = {ACTIONS_KEY: np.asarray(chunk, dtype=np.float32)}
        if diagnose:
            out["direction"] = -1 if word is None else int(word)
        out["server_timing"] = {"infer_ms": (time.perf_counter() - t0) * 1e3}
        return out

    async def _reply_error(self, ws, text: str) -> None:
        self.errors += 1
        log.info("request from %s refused: %s", ws.remote_address, text)
        await ws.send(text)

    async def _handler(self, ws) -> None:
        import websockets

        loop = asyncio.get_running_loop()
        episode: dict = {}  # this connection's episode state (see the module docstring)
        try:
            await ws.send(wire.packb(self.metadata))
            async for frame in ws:
                if isinstance(frame, str):
                    await self._reply_error(ws, "requests are binary msgpack frames; this was a text frame")
                    continue
                if len(frame) > self.config.max_message_bytes:
                    await self._reply_error(ws, f"request of {len(frame)} bytes exceeds the server's limit of "
                                                f"{self.config.max_message_bytes} bytes (metadata 'max_message_bytes')")
                    continue
                try:
                    msg = wire.unpackb(frame)
                    obs, diagnose = parse_request(msg, self.metadata)
                except (wire.WireError, RequestError) as e:
                    await self._reply_error(ws, str(e))
                    continue
                if msg.get(RESET_KEY, False):
                    episode = {}
                try:
                    out = await loop.run_in_executor(self._executor, self.infer, obs, diagnose, episode)
                except Exception as e:  # the policy failed on a valid request: say so, keep serving
                    log.exception("inference failed")
                    await self._reply_error(ws, f"inference failed: {type(e).__name__}: {e}")
                    continue
                await ws.send(wire.packb(out))
                self.served += 1
        except websockets.ConnectionClosed:  # a client that went away mid-request: nothing to answer
            log.info("connection from %s closed", ws.remote_address)

    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        key = self.config.api_key
        if key is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                          "missing or wrong 'Authorization: Api-Key <key>' header\n")
        return None

    # --- running ------------------------------------------------------------------------------
    async def serve(self, started: threading.Event | None = None, stop: asyncio.Event | None = None) -> None:
        from websockets.asyncio.server import serve

        cfg = self.config
        async with serve(self._handler, cfg.host, cfg.port, compression=None,
                         max_size=cfg.max_message_bytes * HARD_CAP_FACTOR, process_request=self._process_request,
                         ping_interval=None) as server:
            self.port = int(next(iter(server.sockets)).getsockname()[1])
            log.info("serving %s on ws://%s:%d", self.rollout.name, cfg.host, self.port)
            if started is not None:
                started.set()
            if stop is None:
                await server.serve_forever()
            else:
                await stop.wait()

    def serve_forever(self) -> None:
        asyncio.run(self.serve())

    @contextmanager
    def running(self) -> Iterator[str]:
        """Serve in a background thread for the duration of the block; yields ws://host:port."""
        started = threading.Event()
        state: dict[str, Any] = {}

        def run():
            loop = asyncio.new_event_loop()
            state["loop"] = loop
            state["stop"] = stop = asyncio.Event()
            try:
                loop.run_until_complete(self.serve(started, stop))
            except BaseException as e:  # surfaced to the caller below
                state["error"] = e
                started.set()
            finally:
                loop.close()

        t = threading.Thread(target=run, name="policy-server", daemon=True)
        t.start()
        started.wait(60)
        if "error" in state or self.port is None:
            raise RuntimeError(f"the policy server did not start: {state.get('error')!r}")
        try:
            yield f"ws://{self.config.host}:{self.port}"
        finally:
            state["loop"].call_soon_threadsafe(state["stop"].set)
            t.join(30)


def main(cfg) -> None:
    """`serve.py`'s body: load the policy through the one loader and serve it."""
    from anchoralign.models.rollout import load_rollout_policy

    policy = cfg.get("policy")
    if policy in (None, "", "???"):
        raise ValueError("serve.py needs policy=PATH (an export/ folder of a train.py run, or a .ckpt)")
    config = ServerConfig(host=str(cfg.host), port=int(cfg.port), api_key=cfg.get("api_key"),
                          max_message_bytes=int(cfg.get("max_message_bytes") or DEFAULT_MAX_MESSAGE_BYTES))
    rollout = load_rollout_policy(str(policy), device=str(cfg.get("device", "cpu")))
    server = PolicyServer(rollout, config)
    print(f"serving {policy} on ws://{config.host}:{config.port}" + (" (Api-Key required)" if config.api_key else ""),
          flush=True)
    server.serve_forever()
