"""VQA/caption corpus: answers are right on constructed scenes, round trip, splits, vocabulary."""

import json

import numpy as np
import pytest

from anchoralign.data.vqa import VQACorpus, collect_vqa, decode_png, encode_png
from anchoralign.sim.tabletop import SceneSpec, TabletopConfig, TabletopEnv, world_words
from anchoralign.sim.tabletop.scene import ObjectSpec, PlateSpec
from anchoralign.sim.tabletop.vocabulary import DIRECTION_WORDS, SCATTER_WORDS, tokenize_words
from anchoralign.sim.tabletop.vqa import QTYPES, T_TASK_DIRECTION, T_TASK_DONE, caption, grid_cell, sample_vqa_scene, scene_questions

ALL = {q: 1000 for q in QTYPES}


def _scene():
    # robot frame: +x forward (away from the base), +y left
    return SceneSpec(
        objects=(
            ObjectSpec("red", "mug", (0.0, 0.20)),  # far left
            ObjectSpec("blue", "cube", (0.0, -0.20)),  # far right
            ObjectSpec("pink", "ball", (0.10, 0.0)),  # forward of the plate
            ObjectSpec("green", "bowl", (-0.10, -0.01)),  # on the plate
        ),
        plates=(PlateSpec((-0.10, 0.0)),),
        split="vqa",
    )


def _qa(scene, eef=(0.0, 0.2, 1.1)):
    return {(q.question, q.answer) for q in scene_questions(scene, eef, 0, ALL)}


def test_answers_on_a_constructed_scene():
    qa = _qa(_scene())
    expected = {
        ("how many objects are on the table ?", "four"),
        ("how many cubes are there ?", "one"),
        ("is the red mug left of the blue cube ?", "yes"),
        ("is the blue cube left of the red mug ?", "no"),
        ("is the pink ball in front of the plate ?", "yes"),
        ("is the plate behind the pink ball ?", "yes"),
        ("which way is the red mug from the blue cube ?", "left"),
        ("which way is the blue cube from the red mug ?", "right"),
        ("which way is the pink ball from the plate ?", "forward"),
        ("which way is the plate from the pink ball ?", "backward"),
        ("what is on the plate ?", "green bowl"),
        ("is the green bowl on the plate ?", "yes"),
        ("which way is the gripper from the red mug ?", "up"),
        # grounding: the 3 x 3 grid over the VQA region (x: back/middle/front, y: right/centre/left)
        ("where is the red mug ?", "middle left"),
        ("where is the blue cube ?", "middle right"),
        ("where is the pink ball ?", "front centre"),
        # the language-action diagnostic's own questions
        (T_TASK_DIRECTION[0].format(task="pick up the red mug and place it on the plate"), "down"),
        (T_TASK_DONE[0].format(task="pick up the green bowl and place it on the plate"), "yes"),
        (T_TASK_DONE[0].format(task="pick up the red mug and place it on the plate"), "no"),
    }
    missing = expected - qa
    assert not missing, missing
    # the gripper hovers over the mug; this question comes in two phrasings, like colour and shape
    assert {a for q, a in qa if q in ("which way is the red mug from the gripper ?",
                                      "which way should the gripper move to reach the red mug ?")} == {"down"}
    assert {a for q, a in qa if q in ("what colour is the mug ?", "which colour is the mug ?")} == {"red"}
    assert {a for q, a in qa if q in ("what shape is the pink object ?", "what is the pink object ?")} == {"ball"}
    wrong = {("is the red mug left of the blue cube ?", "no"), ("which way is the red mug from the blue cube ?", "right")}
    assert not wrong & qa
    # ambiguous relations are not asked: mug and cube share x, so no in-front/behind question about them
    assert not any(q.startswith("is the red mug in front of the blue cube") for q, _ in qa)
    # the exist questions are true/false as stated
    for q, a in qa:
        if q.startswith("is there a "):
            name = q[len("is there a ") : -2]
            assert a == ("yes" if name in {o.name for o in _scene().objects} else "no"), q


def test_grid_cells_and_their_margin():
    assert grid_cell((0.13, 0.27)) == "front left" and grid_cell((-0.19, -0.27)) == "back right"
    assert grid_cell((-0.03, 0.0)) == "middle centre"
    edge = -0.20 + (0.14 + 0.20) / 3  # the back/middle border
    assert grid_cell((edge + 0.01, 0.0)) is None and grid_cell((edge + 0.02, 0.0)) == "middle centre"


def test_caption_orders_objects_left_to_right():
    assert caption(_scene()) == "a red mug , a pink ball , a green bowl and a blue cube on the table"


def test_answers_are_short_and_in_vocabulary():
    words = set(world_words())
    answers_by_type = {}
    for i in range(300):
        rng = np.random.default_rng([1, i])
        s = sample_vqa_scene(rng)
        for q in scene_questions(s, (-0.1, 0.0, 1.0), rng):
            assert set(tokenize_words(q.question)) <= words, q
            assert set(tokenize_words(q.answer)) <= words, q
            if q.qtype != "caption":
                assert 1 <= len(q.answer.split()) <= 2, q
            answers_by_type.setdefault(q.qtype, []).append(q.answer)
    answers = {a for v in answers_by_type.values() for a in v}
    assert set(DIRECTION_WORDS) <= answers
    assert set(SCATTER_WORDS) <= answers
    # the majority answer of each type is a poor guess
    for t, v in answers_by_type.items():
        if t in ("caption",):
            continue
        top = max(v.count(a) for a in set(v)) / len(v)
        assert top < 0.6, (t, top)


@pytest.fixture(scope="module")
def corpus_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("vqa") / "corpus"
    summary = collect_vqa(n_scenes=12, out=out, seed=3, image_size=32, heldout_fraction=0.25, progress=False)
    return out, summary


@pytest.mark.mujoco
@pytest.mark.subprocess
def test_two_rendering_processes_write_the_same_corpus(corpus_dir, tmp_path):
    """collect_vqa(workers=2): spawned processes render blocks of scenes, the parent writes them in order."""
    import pyarrow.parquet as pq

    one, _ = corpus_dir  # 12 scenes, one process
    two = collect_vqa(n_scenes=12, out=tmp_path / "two", seed=3, image_size=32, heldout_fraction=0.25, progress=False,
                      workers=2)
    assert json.loads((tmp_path / "two" / "meta.json").read_text())["workers"] == 2 and two.n_scenes == 12
    for name in ("scenes.parquet", "qa.parquet"):
        assert pq.read_table(tmp_path / "two" / name).equals(pq.read_table(one / name)), name
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        collect_vqa(n_scenes=2, out=tmp_path / "bad", workers=0, progress=False)


@pytest.mark.mujoco
def test_corpus_round_trip(corpus_dir):
    out, summary = corpus_dir
    meta = json.loads((out / "meta.json").read_text())
    assert meta["n_scenes"] == 12 and meta["splits"]["heldout"]["scenes"] == 3
    tr, ho = VQACorpus(out, "train"), VQACorpus(out, "heldout")
    assert len(tr) + len(ho) == summary.n_items == meta["n_items"]
    assert not set(tr.scene_ids) & set(ho.scene_ids)
    assert {it.split for it in tr} == {"train"} and {it.split for it in ho} == {"heldout"}
    # re-render scene 0 and regenerate its questions: the stored corpus holds exactly these
    sid = 0
    corpus = VQACorpus(out, "all")
    rng = np.random.default_rng([3, sid])
    scene = sample_vqa_scene(rng)
    env = TabletopEnv(TabletopConfig(image_size=32, n_objects=(2, 7), max_objects=8))
    try:
        obs = env.reset(sid, scene=scene)
        expect = [(q.question, q.answer, q.qtype) for q in scene_questions(scene, env.eef_pos, rng)]
    finally:
        env.close()
    items = [it for it in corpus if it.scene_id == sid]
    assert [(it.question, it.answer, it.qtype) for it in items] == expect
    for cam in ("front", "wrist"):
        img = items[0].images[cam]
        assert img.dtype == np.uint8 and img.shape == (32, 32, 3)
        np.testing.assert_array_equal(img, obs.images[cam])


def test_png_round_trip_is_lossless():
    img = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_png(encode_png(img)), img)


def test_bad_arguments_fail_before_rendering(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(FileExistsError, match="overwrite"):
        collect_vqa(n_scenes=2, out=tmp_path / "full", progress=False)
    with pytest.raises(ValueError, match="n_scenes"):
        collect_vqa(n_scenes=0, out=tmp_path / "new", progress=False)
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "meta.json").write_text(json.dumps({"format": "anchoralign-vqa"}))
    with pytest.raises(ValueError, match="split"):
        VQACorpus(tmp_path / "c", "test")
    with pytest.raises(FileNotFoundError, match="collect.py kind=vqa"):
        VQACorpus(tmp_path / "missing")


@pytest.mark.mujoco
def test_pretraining_refuses_a_corpus_smaller_than_it_asks_for(corpus_dir):
    from omegaconf import OmegaConf

    from anchoralign.training.pretrain_vlm import ensure_corpus

    out, _ = corpus_dir  # 12 scenes
    assert ensure_corpus(OmegaConf.create({"corpus_dir": str(out), "n_scenes": 12})) == out
    with pytest.raises(ValueError, match="holds 12 scenes but pretraining asks for 6000"):
        ensure_corpus(OmegaConf.create({"corpus_dir": str(out), "n_scenes": 6000}))


@pytest.mark.mujoco
def test_segmentation_is_stored_and_labels_each_object(corpus_dir):
    """Instance labels round-trip, and each object's projected centre lands on its own label."""
    from anchoralign.sim.tabletop.env import CAMERA_NAMES, SEG_GRIPPER, SEG_PLATE

    out, _ = corpus_dir
    corpus = VQACorpus(out, "all")
    assert corpus.has_segmentation and json.loads((out / "meta.json").read_text())["version"] == 3
    assert all(len(corpus.scene(s)["eef_pos"]) == 3 for s in corpus.scene_ids)  # version 3: the gripper
    env = TabletopEnv(TabletopConfig(image_size=32, n_objects=(2, 7), max_objects=8))
    hits = total = 0
    try:
        for sid in corpus.scene_ids[:6]:
            scene = sample_vqa_scene(np.random.default_rng([3, sid]))
            env.reset(sid, scene=scene)
            stored = corpus.segmentation(sid)
            np.testing.assert_array_equal(stored["front"], env.render_segmentation()["front"])
            seg = stored["front"]
            assert seg.dtype == np.uint8 and seg.shape == (32, 32) and SEG_PLATE in seg
            assert set(np.unique(seg).tolist()) <= {0, SEG_PLATE, SEG_GRIPPER} | set(range(1, len(scene.objects) + 1))
            cam = env.model.camera(CAMERA_NAMES["front"]).id
            pos, rot = env.data.cam_xpos[cam], env.data.cam_xmat[cam].reshape(3, 3)
            f = 16 / np.tan(np.radians(env.model.cam_fovy[cam]) / 2)
            for k in range(len(scene.objects)):
                pc = rot.T @ (env.object_pos(k) - pos)  # camera frame: looks along -z, y up
                u, v = int(16 + f * pc[0] / -pc[2]), int(16 - f * pc[1] / -pc[2])
                if 0 <= u < 32 and 0 <= v < 32:
                    total += 1
                    hits += int(seg[v, u] == k + 1)
    finally:
        env.close()
    assert total >= 15 and hits >= 0.8 * total  # the rest: hidden behind another object or the arm


@pytest.mark.mujoco
def test_a_version_1_corpus_says_how_to_get_segmentation(corpus_dir, tmp_path):
    import shutil

    import pyarrow.parquet as pq

    out, _ = corpus_dir
    old = tmp_path / "v1"
    shutil.copytree(out, old)
    t = pq.read_table(old / "scenes.parquet")
    pq.write_table(t.drop(["front_seg", "wrist_seg"]), old / "scenes.parquet")
    c = VQACorpus(old, "all")
    assert not c.has_segmentation and len(c) > 0  # still readable for VQA
    with pytest.raises(ValueError, match="no segmentation columns.*overwrite=true"):
        c.segmentation(c.scene_ids[0])
