"""The tabletop world: shapes, seeding, the action mapping, the vocabulary split, success."""

import numpy as np
import pytest

from anchoralign.sim.tabletop import (
    HELDOUT_COLOURS,
    HELDOUT_SHAPES,
    TRAIN_COLOURS,
    TRAIN_SHAPES,
    ObjectSpec,
    Observation,
    TabletopConfig,
    TabletopEnv,
    sample_scene,
    world_words,
)
from anchoralign.sim.tabletop.scene import PlateSpec
from anchoralign.sim.tabletop.vocabulary import tokenize_words

pytestmark = pytest.mark.mujoco


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv(TabletopConfig())
    yield e
    e.close()


def test_reset_and_step_shapes(env):
    obs = env.reset(3)
    assert isinstance(obs, Observation)
    assert set(obs.images) == {"front", "wrist"}
    for img in obs.images.values():
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert img.std() > 5  # a rendered scene, not a blank frame
    assert obs.proprio.shape == (8,) and obs.proprio.dtype == np.float32
    assert obs.instruction == env.instruction == env.scene.instruction
    t = env.scene.target_object
    assert obs.instruction == f"pick up the {t.colour} {t.shape} and place it on the plate"
    obs2, success, done, info = env.step(np.zeros(7))
    assert obs2.images["front"].shape == (64, 64, 3) and not success and not done and info["step"] == 1
    # the front image is upright: the (white) table fills the bottom rows, not the top ones
    front = obs.images["front"].astype(float)
    assert front[-8:].mean() > front[:4].mean()


def test_seeded_reset_is_reproducible(env):
    a = env.reset(11)
    sa = env.scene
    b = env.reset(11)
    assert env.scene == sa
    for cam in a.images:
        np.testing.assert_array_equal(a.images[cam], b.images[cam])
    np.testing.assert_array_equal(a.proprio, b.proprio)
    c = env.reset(12)
    assert env.scene != sa


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_translation_actions_move_the_eef_along_world_axes(env, axis):
    env.reset(5)
    p0 = env.eef_pos
    a = np.zeros(7)
    a[axis] = 1.0
    for _ in range(4):
        env.step(a)
    d = env.eef_pos - p0
    assert d[axis] > 0.02, f"+{'xyz'[axis]} action moved the eef by {d}"
    others = [d[k] for k in range(3) if k != axis]
    assert max(abs(v) for v in others) < 0.5 * d[axis]


def test_gripper_one_closes_zero_opens(env):
    obs = env.reset(5)
    open_q = obs.proprio[6] - obs.proprio[7]
    for _ in range(8):
        obs, *_ = env.step([0, 0, 0, 0, 0, 0, 1.0])
    closed_q = obs.proprio[6] - obs.proprio[7]
    assert closed_q < 0.5 * open_q
    for _ in range(8):
        obs, *_ = env.step([0, 0, 0, 0, 0, 0, 0.0])
    assert obs.proprio[6] - obs.proprio[7] > 0.9 * open_q


def test_bad_action_is_rejected(env):
    env.reset(0)
    with pytest.raises(ValueError, match="7 finite numbers"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError):
        env.step([np.nan] * 7)


def test_frames_are_rendered_only_when_read_and_only_for_their_own_state(monkeypatch):
    """A rollout that replans every few steps never reads the observations in between: their frames are
    not rendered. Read, they show the state the observation was made in; read after the env moved on,
    they raise instead of showing a later state."""
    import pickle

    env = TabletopEnv(TabletopConfig(lazy_frames=True))
    renders = []
    real = env.render
    monkeypatch.setattr(env, "render", lambda: renders.append(env.t) or real())
    obs = env.reset(5)
    assert set(obs.images) == {"front", "wrist"} and "front" in obs.images and len(obs.images) == 2
    for _ in range(3):
        obs, *_ = env.step(np.array([0.5, 0, 0, 0, 0, 0, 0]))
    assert renders == []  # four observations, none read
    front = obs.images["front"]
    assert renders == [3]
    np.testing.assert_array_equal(front, real()["front"])  # the frame of the state at step 3
    assert obs.images["wrist"] is obs.images["wrist"] and renders == [3]  # one render serves both cameras
    moved, *_ = env.step(np.array([0.5, 0, 0, 0, 0, 0, 0]))
    assert not np.array_equal(moved.images["front"], front)  # the arm moved: a new frame
    stale, *_ = env.step(np.zeros(7))
    env.step(np.zeros(7))
    with pytest.raises(RuntimeError, match="read after the env had stepped"):
        stale.images["front"]
    obs, *_ = env.step(np.zeros(7))
    obs.images["front"] = np.zeros((64, 64, 3), np.uint8)  # a perturbation's edit keeps the other camera's frame
    assert obs.images["front"].max() == 0 and obs.images["wrist"].std() > 5
    back = pickle.loads(pickle.dumps(obs.images))
    assert type(back) is dict and set(back) == {"front", "wrist"} and back["front"].max() == 0
    env.close()


def test_vocabulary_split():
    assert len(set(TRAIN_COLOURS) | set(HELDOUT_COLOURS)) >= 8
    assert {"purple", "pink"} <= set(TRAIN_COLOURS) | set(HELDOUT_COLOURS)
    assert "pink" in HELDOUT_COLOURS and not set(HELDOUT_COLOURS) & set(TRAIN_COLOURS)
    assert {"mug", "cube", "bowl"} <= set(TRAIN_SHAPES) and HELDOUT_SHAPES
    heldout_as_distractor = 0
    for seed in range(300):
        s = sample_scene(seed)
        t = s.target_object
        assert t.colour in TRAIN_COLOURS and t.shape in TRAIN_SHAPES, (seed, t)
        assert 3 <= len(s.objects) <= 4 and len(s.plates) == 1
        assert sum(o.name == t.name for o in s.objects) == 1  # the instruction names one object
        heldout_as_distractor += any(o.colour in HELDOUT_COLOURS or o.shape in HELDOUT_SHAPES for o in s.objects)
        h = sample_scene(seed, split="heldout").target_object
        assert h.colour in HELDOUT_COLOURS or h.shape in HELDOUT_SHAPES, (seed, h)
    assert heldout_as_distractor > 50  # held-out attributes do appear, as distractors


def test_scene_layout_keeps_objects_apart():
    for seed in range(100):
        s = sample_scene(seed, n_objects=4)
        items = [(o.xy, o.footprint) for o in s.objects] + [(p.xy, 0.07) for p in s.plates]
        for i in range(len(items)):
            for j in range(i):
                (a, ra), (b, rb) = items[i], items[j]
                assert np.hypot(a[0] - b[0], a[1] - b[1]) >= ra + rb + 0.04


def test_success_predicate_on_constructed_scenes(env):
    plate = PlateSpec((0.0, 0.1))
    on = ObjectSpec("red", "cube", (0.01, 0.1), 0.3)
    off = ObjectSpec("red", "cube", (0.0, -0.12), 0.3)
    other = ObjectSpec("blue", "mug", (-0.1, -0.15), 0.0)
    from anchoralign.sim.tabletop import SceneSpec

    env.reset(0, scene=SceneSpec((on, other), (plate,), target=0))
    for _ in range(3):
        env.step([0, 0, 0, 0, 0, 0, 0])
    assert env.is_success()
    env.reset(0, scene=SceneSpec((off, other), (plate,), target=0))
    env.step([0, 0, 0, 0, 0, 0, 0])
    assert not env.is_success()
    # the distractor on the plate does not count
    env.reset(0, scene=SceneSpec((off, ObjectSpec("blue", "mug", (0.0, 0.1))), (plate,), target=0))
    env.step(np.zeros(7))
    assert not env.is_success()


def test_light_robot_hides_the_meshes(env):
    m = env.model
    visible_faces = sum(int(m.mesh_facenum[m.geom_dataid[g]]) for g in range(m.ngeom) if m.geom_type[g] == 7 and m.geom_group[g] == 1)
    assert visible_faces < 30_000  # the full Panda look is ~180k triangles
    assert m.vis.quality.offsamples == 0


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="n_objects"):
        TabletopConfig(n_objects=(4, 3))
    with pytest.raises(ValueError, match="cameras"):
        TabletopConfig(cameras=("front", "side"))
    with pytest.raises(ValueError, match="split"):
        sample_scene(0, split="test")


def test_world_words_cover_instructions():
    words = set(world_words())
    for seed in range(50):
        for split in ("train", "heldout"):
            assert set(tokenize_words(sample_scene(seed, split=split).instruction)) <= words
    assert all(w == w.lower() for w in words)


def test_an_env_dropped_without_close_leaves_newer_envs_frames_intact():
    # mujoco.Renderer frees its GL objects in whichever context is current; under OSMesa a dropped
    # older env used to delete the newer env's framebuffer (frames of mean ~25 instead of ~215)
    import gc

    old = TabletopEnv(TabletopConfig())
    ref = old.reset(0).images
    ref_seg = old.render_segmentation()
    new = TabletopEnv(TabletopConfig())
    del old
    gc.collect()
    obs = new.reset(0)
    for cam in ref:
        np.testing.assert_array_equal(obs.images[cam], ref[cam])
    seg = new.render_segmentation()
    for cam in ref_seg:
        np.testing.assert_array_equal(seg[cam], ref_seg[cam])
    new.close()


@pytest.mark.subprocess
def test_a_process_that_exits_with_an_env_open_prints_nothing():
    """Rollout workers exit with their env still open: its __del__ then runs while the interpreter tears
    its modules down, and used to print "Exception ignored ... 'NoneType' object is not callable"."""
    import os
    import subprocess
    import sys

    code = ("from anchoralign.sim.tabletop import TabletopEnv, TabletopConfig\n"
            "env = TabletopEnv(TabletopConfig())\nenv.reset(0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Exception ignored" not in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
