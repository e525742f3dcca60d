"""The warm-start store: a finished warm-up is reused exactly when the warm-up would read the same things."""

import json
import tempfile
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from safetensors.torch import load_file

from anchoralign.models.policy import build_policy
from anchoralign.training.completion import config_digests
from anchoralign.training.warm_start import (EPISODE_GROUNDING, STATE_FILE, WarmStartStore, warm_start_key,
                                             warmed_modules)

from test_train import composed, dataset, small  # noqa: F401  (dataset: the synthetic LeRobot fixture)

WARMUP = ["callbacks.head_warmup.steps=20", "callbacks.head_warmup.batch_size=8", "callbacks.head_warmup.cache_batch_size=4",
          "callbacks.head_warmup.locator_scenes=6", "callbacks.head_warmup.locator_steps=20",
          "callbacks.head_warmup.locator_batch_size=4", "callbacks.head_warmup.hover_scenes=6",
          "callbacks.head_warmup.hover_steps=20"]


def built(cfg, shift=0.0):
    """The run's policy and DataModule; `shift` moves every warmed weight (another initialisation)."""
    dm = instantiate(cfg.data)
    dm.setup("fit")
    policy = build_policy(cfg)
    with torch.no_grad():
        for m in warmed_modules(policy).values():
            for p in m.parameters():
                p.add_(shift)
    policy.set_proprio_bounds(dm.norm_stats.proprio_q01, dm.norm_stats.proprio_q99)
    return policy, dm


def key_of(cfg, policy, dm, warmup=None):
    from omegaconf import OmegaConf

    run = OmegaConf.to_container(cfg, resolve=True)
    return warm_start_key(policy, dm, warmup or {"steps": 20}, run)["key"]


def test_the_key_follows_what_the_warmup_reads_and_nothing_else(dataset, tmp_path):
    cfg = composed(small(dataset, tmp_path))
    policy, dm = built(cfg)
    k = key_of(cfg, policy, dm)
    assert k == key_of(cfg, policy, dm) and len(k) == 24
    # the warm-up's own settings
    assert key_of(cfg, policy, dm, {"steps": 21}) != k
    # the initial weights of a module it trains, and the backbone it reads
    with torch.no_grad():
        policy.action_head.parameters().__next__().add_(1e-3)
    assert key_of(cfg, policy, dm) != k
    policy, dm = built(cfg)
    with torch.no_grad():
        next(policy.backbone.parameters()).add_(1e-3)
    assert key_of(cfg, policy, dm) != k
    # not what it never reads: the alignment head, the finetuning objective
    policy, dm = built(cfg)
    with torch.no_grad():
        next(policy.align_head.parameters()).add_(1.0)
    assert key_of(cfg, policy, dm) == k
    bc = composed(small(dataset, tmp_path, ["+experiment=bc_baseline"]))
    assert key_of(bc, *built(bc)) == k  # the LoRA arms of a seed share one warm-up
    # a policy flag that changes the forward pass without a weight
    flag = composed(small(dataset, tmp_path, ["policy.use_proprio=false"]))
    assert key_of(flag, *built(flag)) != k
    # ... but not Knowledge Insulation's: a stop-gradient and FAST rows the warm-up never feeds (the KI arm
    # shares the seed's warm-up); the FAST rows exist and are not hashed
    ki = composed(small(dataset, tmp_path, ["+policy.insulate_action_head=true", "+policy.action_tokens=16"]))
    kp, kdm = built(ki)
    assert kp.action_token_rows is not None and kp.insulate_action_head and key_of(ki, kp, kdm) == k
    # the data: the split (another split seed), not the shuffling seed (which only finetuning's batches follow)
    split = composed(small(dataset, tmp_path, ["data.split_seed=5"]))
    assert key_of(split, *built(split)) != k
    shuffled = composed(small(dataset, tmp_path, ["data.seed=5"]))
    assert key_of(shuffled, *built(shuffled)) == k
    # LoRA whose B is zero adds nothing: the frozen arm (no adapters) shares the LoRA arms' warm-up, and so
    # does another run seed whose warm-up seed is the same (its LoRA A differs)
    frozen = composed(small(dataset, tmp_path, ["+experiment=frozen_backbone"]))
    fp, fdm = built(frozen)
    assert not any(".lora_" in n for n in fp.state_dict()) and key_of(frozen, fp, fdm) == k
    other = composed(small(dataset, tmp_path, ["seed=7", "warmup_seed=0"]))
    torch.manual_seed(7)  # as the run seeds everything before it builds the policy
    op, odm = built(other)
    torch.manual_seed(0)
    a_of = lambda pol: next(t for n, t in pol.backbone.state_dict().items() if "lora_A" in n)  # noqa: E731
    assert not torch.equal(a_of(op), a_of(built(cfg)[0])) and key_of(other, op, odm) == k
    # ... but not a warm-up of another seed, nor LoRA that acts (a B that is not zero)
    reseeded = composed(small(dataset, tmp_path, ["warmup_seed=1"]))
    assert key_of(reseeded, *built(reseeded)) != k
    policy, dm = built(cfg)
    with torch.no_grad():
        next(t for n, t in policy.backbone.named_parameters() if "lora_B" in n).add_(1e-3)
    assert key_of(cfg, policy, dm) != k


def test_an_entry_round_trips_and_a_damaged_one_is_recomputed(dataset, tmp_path, caplog):
    cfg = composed(small(dataset, tmp_path))
    a, dm = built(cfg)
    b, _ = built(cfg, shift=0.5)  # another initialisation
    store = WarmStartStore(tmp_path / "store")
    parts = warm_start_key(a, dm, {"steps": 1}, None)
    table = torch.randn(3, 14, 5)
    path = store.save(parts, a, {"val_loss_action_after": 0.25}, table)
    assert path.name == parts["key"] and not list(store.root.glob(".*.tmp"))
    assert store.load("nope", b) is None
    hit = store.load(parts["key"], b)
    assert hit is not None and hit.result == {"val_loss_action_after": 0.25}
    torch.testing.assert_close(hit.episode_grounding, table)
    assert any(not torch.equal(x, y) for x, y in zip(a.action_head.state_dict().values(),
                                                      built(cfg, shift=0.5)[0].action_head.state_dict().values()))
    for name, module in warmed_modules(a).items():
        for (n, x), (_, y) in zip(module.state_dict().items(), warmed_modules(b)[name].state_dict().items()):
            assert torch.equal(x, y), (name, n)
    # the backbone is not in an entry (it is in the key)
    assert not any(k.startswith("backbone.") for k in load_file(str(path / STATE_FILE)))
    assert EPISODE_GROUNDING in load_file(str(path / STATE_FILE))
    (path / STATE_FILE).write_bytes(b"not a safetensors file")
    c, _ = built(cfg, shift=1.0)
    before = {n: t.clone() for n, t in c.action_head.state_dict().items()}
    assert store.load(parts["key"], c) is None
    assert "cannot be used" in caplog.text
    assert all(torch.equal(t, before[n]) for n, t in c.action_head.state_dict().items())


def test_the_store_folder_is_not_part_of_a_runs_digest(dataset, tmp_path):
    a = config_digests(composed(small(dataset, tmp_path, ["callbacks.head_warmup.store=/x"])))
    b = config_digests(composed(small(dataset, tmp_path, ["callbacks.head_warmup.store=/y"])))
    c = config_digests(composed(small(dataset, tmp_path, ["callbacks.head_warmup.lr=0.5"])))
    assert a == b and a["train"] != c["train"]


def test_train_py_reuses_a_warmup_and_finetunes_to_the_same_weights(dataset, tmp_path):
    """Run 1 warms up and keeps it; run 2 (another run dir, the bc arm) loads it: no warm-up steps are
    logged, and with the same objective the finetuned weights equal run 1's."""
    from safetensors.torch import load_file as load

    from anchoralign.training.run import main as run_main

    store = tmp_path / "store"
    common = [*WARMUP, f"callbacks.head_warmup.store={store}"]
    m1 = run_main(composed(small(dataset, tmp_path / "a", common)))
    entry = m1["head_warmup"]["store_entry"]
    assert "store_load_s" not in m1["head_warmup"] and m1["head_warmup"]["frames"] > 0
    assert len(list(store.iterdir())) == 1
    m2 = run_main(composed(small(dataset, tmp_path / "b", common)))
    assert m2["head_warmup"]["store_entry"] == entry and "store_load_s" in m2["head_warmup"]
    assert m2["head_warmup"]["val_loss_action_after"] == m1["head_warmup"]["val_loss_action_after"]
    w1, w2 = load(str(tmp_path / "a" / "export" / "model.safetensors")), load(str(tmp_path / "b" / "export" / "model.safetensors"))
    assert w1.keys() == w2.keys()
    for k in w1:
        torch.testing.assert_close(w1[k], w2[k], atol=1e-6, rtol=0, msg=k)
    ck = torch.load(tmp_path / "b" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    torch.testing.assert_close(ck["anchoralign"]["episode_grounding"],
                               torch.load(tmp_path / "a" / "checkpoints" / "last.ckpt", map_location="cpu",
                                          weights_only=True)["anchoralign"]["episode_grounding"],
                               equal_nan=True)  # NaN: frames past a shorter episode's end
    m3 = run_main(composed(small(dataset, tmp_path / "c", [*common, "+experiment=bc_baseline"])))
    assert m3["head_warmup"]["store_entry"] == entry  # another arm of the seed: the same warm-up
    m4 = run_main(composed(small(dataset, tmp_path / "d", [*common, "callbacks.head_warmup.steps=25"])))
    assert m4["head_warmup"]["store_entry"] != entry and len(list(store.iterdir())) == 2
    meta = json.loads((store / m4["head_warmup"]["store_entry"].split("/")[-1] / "entry.json").read_text())
    assert meta["result"]["frames"] == m4["head_warmup"]["frames"] and set(meta["key"]) >= {"data", "policy_state", "package"}
    with pytest.raises(KeyError):
        m4["head_warmup"]["store_load_s"]


def test_the_demo_frame_cache_made_in_a_second_process_gives_the_same_run(dataset, tmp_path, monkeypatch):
    """head_warmup.parallel_cache: the demo frames are cached in a forked process (with its own loader worker)
    while the locator's scenes are rendered and fitted here. It changes when the cache is made, not what:
    the same store key, warm-up figures, per-frame answers and finetuned weights, to the bit."""
    from anchoralign.training.run import main as run_main

    handover = tmp_path / "tmp"
    handover.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(handover))  # where ForkedDemoCache hands the cache over
    runs = {}
    for parallel in (False, True):
        out = tmp_path / f"parallel_{parallel}"
        runs[parallel] = run_main(composed(small(dataset, out, [*WARMUP, "data.num_workers=1",
                                                                 f"callbacks.head_warmup.parallel_cache={parallel}"])))
    seq, par = runs[False]["head_warmup"], runs[True]["head_warmup"]
    assert par.get("cache_beside_locator") is True and "cache_beside_locator" not in seq
    assert Path(par["store_entry"]).name == Path(seq["store_entry"]).name  # how it ran is not part of the key
    for k in ("frames", "val_loss_action_before", "val_loss_action_after", "loss_action_final",
              "locator_heldout_target_xy_cm", "offset_locator_heldout_offset_xy_cm"):
        assert par[k] == seq[k], k
    w = {p: load_file(str(tmp_path / f"parallel_{p}" / "export" / "model.safetensors")) for p in runs}
    assert w[True].keys() == w[False].keys()
    assert all(torch.equal(w[True][k], w[False][k]) for k in w[False]), [k for k in w[False] if not torch.equal(w[True][k], w[False][k])]
    g = {p: torch.load(tmp_path / f"parallel_{p}" / "checkpoints" / "last.ckpt", map_location="cpu",
                       weights_only=True)["anchoralign"]["episode_grounding"] for p in runs}
    torch.testing.assert_close(g[True], g[False], atol=0, rtol=0, equal_nan=True)
    assert not list(handover.glob("anchoralign-demo-cache-*"))  # the hand-over folder is gone


def test_a_failing_second_process_says_what_to_do(dataset, tmp_path, monkeypatch):
    from anchoralign.training import head_warmup

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(head_warmup, "cache_datamodule", broken)
    cfg = composed(small(dataset, tmp_path, WARMUP))
    policy, dm = built(cfg)
    with head_warmup.ForkedDemoCache(policy, dm, head_warmup.HeadWarmupConfig(steps=1)) as job:
        with pytest.raises(RuntimeError, match=r"(?s)OSError: disk full.*parallel_cache=false"):
            job.result()
        folder = job.dir
    assert not folder.exists()


def test_the_time_line_splits_the_train_stage():
    from anchoralign.training.train_policy import warmup_time_line

    line = warmup_time_line({"locator_cache_s": 10, "locator_train_s": 5, "cache_s": 20, "train_s": 15, "frames": 9}, 100)
    assert line == ("warm-up 50 s (locator scenes 10 s, locator fit 5 s, demo-frame cache 20 s, head steps 15 s), "
                    "finetuning and the rest 50 s")
    assert warmup_time_line({"store_load_s": 2.0, "cache_s": 20}, 30) == "warm-up loaded from the store in 2 s, finetuning 28 s"
    assert warmup_time_line({}, 5) == ""
    # the demo-frame cache made beside the locator stages: its seconds overlapped theirs, the wall time is the warm-up's
    beside = {"locator_cache_s": 10, "locator_train_s": 25, "cache_s": 30, "train_s": 15, "wall_s": 52, "cache_beside_locator": True}
    assert warmup_time_line(beside, 100) == ("warm-up 52 s (locator scenes 10 s, locator fit 25 s, demo-frame cache "
                                             "(second process, beside the locator stages) 30 s, head steps 15 s), "
                                             "finetuning and the rest 48 s")


def test_a_warmup_another_process_is_computing_is_waited_for_not_recomputed(dataset, tmp_path):
    """Two copies of a grid command: the second waits for the first's entry; a dead holder's hold is taken."""
    import socket
    import subprocess
    import sys
    import threading

    from anchoralign import holds

    cfg = composed(small(dataset, tmp_path))
    a, dm = built(cfg)
    store = WarmStartStore(tmp_path / "store")
    parts = warm_start_key(a, dm, {"steps": 1}, None)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = store.root / f".{parts['key']}.computing"
        store.root.mkdir(parents=True)
        lock.write_text(json.dumps({"host": socket.gethostname(), "pid": holder.pid,
                                    "start": holds._start_ticks(holder.pid)}))
        threading.Timer(0.3, lambda: store.save(parts, a, {"val_loss_action_after": 0.5}, None)).start()
        hit = store.hold_or_wait(parts["key"], built(cfg, shift=0.5)[0], poll_s=0.05)
        assert hit is not None and hit.result == {"val_loss_action_after": 0.5}
        other = {**parts, "key": "f" * 24}
        (store.root / f".{other['key']}.computing").write_text(lock.read_text())
    finally:
        holder.kill()
        holder.wait()
    assert store.hold_or_wait(other["key"], a, poll_s=0.05) is None  # its holder died: this process computes it
    assert holds.read(store.root / f".{other['key']}.computing")["pid"] == holds.me()["pid"]
    store.release(other["key"])
    assert not (store.root / f".{other['key']}.computing").exists()


def test_the_collections_summary_is_not_part_of_the_data_key(dataset, tmp_path):
    """The same demos collected in another clone, or on a busier machine, load the same warm-up: the summary
    records the output path and the wall time (a 3,037- and a 3,038-byte summary of one dataset missed)."""
    import shutil

    from anchoralign.data.collect import SUMMARY_FILE
    from anchoralign.training.warm_start import data_digest

    def digest(root):
        dm = instantiate(composed(small(root, tmp_path)).data)
        dm.setup("fit")
        return data_digest(dm)

    a, b = tmp_path / "clone_a" / "tiny", tmp_path / "clone_b" / "tiny"
    for root, summary in ((a, {"out": str(a), "wall_time_s": 522.7}), (b, {"out": str(b) + "-longer", "wall_time_s": 945.78})):
        shutil.copytree(dataset, root)
        (root / SUMMARY_FILE).write_text(json.dumps(summary))
    assert (a / SUMMARY_FILE).stat().st_size != (b / SUMMARY_FILE).stat().st_size
    assert digest(a) == digest(b)
    # what the dataset holds still counts: another file under the root changes the key
    (b / "meta" / "extra.json").write_text("{}")
    assert digest(a) != digest(b)
