"""The policy server: openpi wire format, metadata, in-process equality, bad requests answered while
other clients keep being served, API keys, and eval.py through the server (same seeds, same rollouts)."""

from __future__ import annotations

import json
import threading
import urllib.request

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from anchoralign.models.policy import build_policy
from anchoralign.models.rollout import load_rollout_policy
from anchoralign.serving import wire
from anchoralign.serving.client import PolicyClient, RemoteRolloutPolicy, ServerError
from anchoralign.serving.server import PolicyServer, ServerConfig
from anchoralign.training.export import export_policy

from test_artefact import HEAD, LORA, META, Obs, stats

LIMIT = 256 * 1024  # bytes; a two-camera request is ~25 KB at 64 px, ~100 KB at 128 px


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    cfg = {"backbone": {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "pretrained": False, "lora": LORA},
           "action_head": HEAD, "policy": {"num_action_queries": 8, "finetune": "lora"}}
    torch.manual_seed(1)
    policy = build_policy(OmegaConf.create(cfg)).eval()
    with torch.no_grad():
        for n, p in policy.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.05)
    return export_policy(policy, tmp_path_factory.mktemp("served") / "export", cfg, stats(), META)


@pytest.fixture(scope="module")
def rollout(export):
    return load_rollout_policy(export)


@pytest.fixture(scope="module")
def server(rollout):
    srv = PolicyServer(rollout, ServerConfig(port=0, max_message_bytes=LIMIT))
    with srv.running() as url:
        yield srv, url


def request(obs: Obs, **extra) -> dict:
    return {"observation/images/front": obs.images["front"], "observation/images/wrist": obs.images["wrist"],
            "observation/state": obs.proprio, "prompt": obs.instruction, **extra}


def test_wire_format_is_openpis():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    frame = wire.packb({"x": a, "s": np.int64(3)})
    import msgpack

    raw = msgpack.unpackb(frame)
    assert raw["x"] == {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 3, b"dtype": "<i8"}
    back = wire.unpackb(frame)
    assert np.array_equal(back["x"], a) and back["x"].dtype == np.float32 and back["s"] == 3
    with pytest.raises(wire.WireError, match="refused"):
        wire.unpackb(msgpack.packb({"x": {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}}))
    huge = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f8", b"shape": [2 ** 62, 4]}  # wraps in int64
    with pytest.raises(wire.WireError, match="needs 147573952589676412928 bytes"):
        wire.unpackb(msgpack.packb({"x": huge}))
    with pytest.raises(wire.WireError, match="needs 24 bytes, the frame has 4"):
        wire.unpackb(msgpack.packb({"x": {b"__ndarray__": True, b"data": b"abcd", b"dtype": "<f4", b"shape": [2, 3]}}))


def test_metadata_and_actions_equal_in_process(server, rollout):
    srv, url = server
    with PolicyClient(url) as c:
        m = c.metadata
        assert m["observation"]["observation/images/front"] == {"shape": [64, 64, 3], "dtype": "uint8"}
        assert m["observation"]["observation/state"] == {"shape": [8], "dtype": "float32"}
        assert m["instruction_key"] == "prompt" and m["action"]["shape"] == [8, 7] and m["action"]["key"] == "actions"
        for seed in range(3):
            obs = Obs(seed)
            out = c.infer(request(obs, **{"anchoralign/diagnose": True}))
            assert out["actions"].dtype == np.float32 and out["actions"].shape == (8, 7)
            np.testing.assert_array_equal(out["actions"], rollout.act_chunk(obs))
            assert out["direction"] == rollout.diagnose(obs)
            assert out["server_timing"]["infer_ms"] > 0
        assert "direction" not in c.infer(request(Obs(0)))
        big = Obs(5, size=96)  # another size: resized by the server exactly as in-process when asked to
        np.testing.assert_array_equal(c.infer(request(big, **{"anchoralign/resize": True}))["actions"],
                                      rollout.act_chunk(big))


def test_openpi_client_drives_the_server(server, rollout):
    openpi = pytest.importorskip("openpi_client.websocket_client_policy")
    _, url = server
    client = openpi.WebsocketClientPolicy(host=url)
    assert client.get_server_metadata()["action"]["shape"] == [8, 7]
    np.testing.assert_array_equal(client.infer(request(Obs(4)))["actions"], rollout.act_chunk(Obs(4)))
    with pytest.raises(RuntimeError, match="lacks \\['prompt'\\]"):
        client.infer({k: v for k, v in request(Obs(4)).items() if k != "prompt"})


BAD = [
    (lambda r: r.pop("observation/images/wrist"), r"lacks \['observation/images/wrist'\]"),
    (lambda r: r.update({"observation/images/front": np.zeros((32, 32, 3), np.uint8)}),
     r"observation/images/front has shape \[32, 32, 3\], expected \[64, 64, 3\]"),
    (lambda r: r.update({"observation/images/front": np.zeros((64, 64, 3), np.float32)}),
     "observation/images/front has dtype float32, expected uint8"),
    (lambda r: r.update({"observation/images/front": np.zeros((32, 32, 4), np.uint8), "anchoralign/resize": True}),
     r"observation/images/front has shape \[32, 32, 4\], expected \[64, 64, 3\]"),
    (lambda r: r["observation/state"].__setitem__(3, np.nan), "observation/state contains NaN or inf at index 3"),
    (lambda r: r.update({"observation/state": np.zeros(7, np.float32)}), r"observation/state has shape \[7\], expected \[8\]"),
    (lambda r: r.update({"prompt": 5}), "prompt must be a non-empty string"),
    (lambda r: r.update({"padding": b"x" * (LIMIT + 1)}), f"exceeds the server's limit of {LIMIT} bytes"),
]


def test_bad_requests_get_errors_and_every_client_keeps_being_served(server, rollout):
    srv, url = server
    good = rollout.act_chunk(Obs(1))
    with PolicyClient(url) as a, PolicyClient(url) as b:
        for mutate, message in BAD:
            r = request(Obs(1))
            r["observation/state"] = r["observation/state"].copy()
            mutate(r)
            with pytest.raises(ServerError, match=message):
                a.infer(r)
            np.testing.assert_array_equal(b.infer(request(Obs(1)))["actions"], good)  # the other client
            np.testing.assert_array_equal(a.infer(request(Obs(1)))["actions"], good)  # and the same connection
        for frame, message in ((b"\xc1\xc1 not msgpack", "not a msgpack message"), ("hello", "text frame"),
                               (wire.packb([1, 2]), "one msgpack map")):
            a._ws.send(frame)
            reply = a._ws.recv()
            assert isinstance(reply, str) and message in reply
        np.testing.assert_array_equal(a.infer(request(Obs(1)))["actions"], good)


def test_disconnects_and_huge_frames_do_not_stop_the_server(server, rollout):
    import websockets

    srv, url = server
    before = srv.served
    quitter = PolicyClient(url)  # sends a request and leaves before the answer
    quitter._ws.send(wire.packb(request(Obs(2))))
    quitter.close()
    huge = PolicyClient(url)  # a frame past the hard cap: the connection is closed with 1009
    huge._ws.send(wire.packb({"x": b"x" * (5 * LIMIT)}))
    with pytest.raises(websockets.ConnectionClosed) as e:
        huge._ws.recv()
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009
    results = []

    def ask():
        with PolicyClient(url) as c:
            results.append(c.infer(request(Obs(2)))["actions"])

    threads = [threading.Thread(target=ask) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(results) == 3 and all(np.array_equal(r, rollout.act_chunk(Obs(2))) for r in results)
    assert srv.served >= before + 3


def test_api_key_and_health(rollout):
    srv = PolicyServer(rollout, ServerConfig(port=0, api_key="s3cret"))
    with srv.running() as url:
        with pytest.raises(ConnectionError, match="401"):
            PolicyClient(url)
        with pytest.raises(ConnectionError, match="401"):
            PolicyClient(url, api_key="wrong")
        with PolicyClient(url, api_key="s3cret") as c:
            assert c.infer(request(Obs(0)))["actions"].shape == (8, 7)
        with urllib.request.urlopen(url.replace("ws://", "http://") + "/healthz", timeout=10) as r:
            assert r.status == 200
    with pytest.raises(ValueError, match="api_key is empty"):
        ServerConfig(api_key=" ")


@pytest.mark.mujoco
@pytest.mark.rollout
def test_eval_through_the_server_matches_in_process(server, export, conf_dir, tmp_path):
    """eval.py's body with policy=ws://... and with ckpt=<export>: the same episodes, step for step."""
    from hydra import compose, initialize_config_dir
    from omegaconf import open_dict

    from anchoralign.evaluation.run import main

    _, url = server
    runs = {}
    for name, arg in (("local", f"ckpt={export}"), ("served", f"policy={url}")):
        with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
            cfg = compose(config_name="eval", overrides=["progress=false", "benchmark=tabletop", "episodes=2", "workers=1",
                                                         "max_steps=24", "videos_per_cell=0", "tensorboard=false", arg])
        with open_dict(cfg):
            cfg.out_dir = str(tmp_path / name)
        main(cfg)
        runs[name] = [json.loads(line) for line in (tmp_path / name / "eval" / "tabletop" / "episodes.jsonl").open()]
    assert len(runs["local"]) == 2
    keep = ("seed", "success", "steps", "alignment", "params", "error")
    for a, b in zip(runs["local"], runs["served"]):
        assert {k: a.get(k) for k in keep} == {k: b.get(k) for k in keep}
    assert all(r["alignment"] is not None for r in runs["served"])


@pytest.mark.mujoco
@pytest.mark.rollout
def test_served_rollout_frames_equal_in_process(server, rollout):
    """The executed actions are the same: every rendered frame of an episode is identical (also when
    the env renders at another size than the policy's: the server resizes as in-process)."""
    from anchoralign.evaluation.benchmarks import load_benchmark
    from anchoralign.evaluation.runner import RolloutConfig, episode_specs, run_episode

    _, url = server
    bench = load_benchmark("tabletop", 1)
    env = bench.make_env()
    try:
        spec = episode_specs(bench, videos_per_cell=1)[0]
        cfg = RolloutConfig(max_steps=20)
        remote = RemoteRolloutPolicy(url)
        a, b = run_episode(env, rollout, spec, cfg), run_episode(env, remote, spec, cfg)
        remote.close()
    finally:
        env.close()
    assert a.record.error is None and b.record.error is None
    assert a.frames.shape == b.frames.shape and a.frames.shape[0] == 21
    assert np.array_equal(a.frames, b.frames) and a.record.alignment == b.record.alignment


@pytest.mark.slow
def test_serving_benchmark_runs_and_drops_nothing(export):
    """The benchmark end to end (server process + client threads): every reply back, equal to in-process."""
    from anchoralign.benchmarks.serving import main

    rows = main(["--policy", str(export), "--clients", "1,2", "--requests", "3"])
    assert [r["clients"] for r in rows] == [1, 2]
    assert all(r["dropped"] == 0 and r["max_abs_diff"] == 0.0 and r["throughput"] > 0 for r in rows)
    assert all(r["p99_ms"] >= r["p50_ms"] > 0 for r in rows)


def test_a_stateful_policy_keeps_one_episode_per_connection():
    """A policy whose locator reads the episode's first observation (read_at=first): each connection
    has its own episode, started by its first request or by the reset key (the client's reset())."""
    from _policy_inputs import Obs as Obs64
    from _policy_inputs import stats as stats64
    from anchoralign.models.rollout import VLARolloutPolicy
    from test_grounding import _located_policy

    meta = {"cameras": ["front", "wrist"], "image_size": 64}
    ref = VLARolloutPolicy(_located_policy("first"), stats64(), meta)
    ref.reset()
    ref.act_chunk(Obs64(0))
    latched = ref.act_chunk(Obs64(1))  # acting on Obs(0)'s reading
    ref.reset()
    fresh = ref.act_chunk(Obs64(1))
    srv = PolicyServer(VLARolloutPolicy(_located_policy("first"), stats64(), meta), ServerConfig(port=0, max_message_bytes=LIMIT))
    with srv.running() as url, PolicyClient(url) as a, PolicyClient(url) as b:
        assert a.metadata["episode_state"] is True and a.metadata["reset_key"] == "anchoralign/reset"
        a.infer(request(Obs64(0)))
        b.infer(request(Obs64(1)))  # b's episode reads its own first observation: nothing of a's leaks
        np.testing.assert_allclose(a.infer(request(Obs64(1)))["actions"], latched, atol=1e-6)
        np.testing.assert_allclose(b.infer(request(Obs64(1)))["actions"], fresh, atol=1e-6)
        np.testing.assert_allclose(a.infer(request(Obs64(1), **{"anchoralign/reset": True}))["actions"], fresh, atol=1e-6)
        with pytest.raises(ServerError, match="anchoralign/reset must be true or false"):
            a.infer(request(Obs64(1), **{"anchoralign/reset": 1}))
        remote = RemoteRolloutPolicy(url)
        remote.reset()
        remote.act_chunk(Obs64(0))
        np.testing.assert_allclose(remote.act_chunk(Obs64(1)), latched, atol=1e-6)
        remote.reset()
        np.testing.assert_allclose(remote.act_chunk(Obs64(1)), fresh, atol=1e-6)
