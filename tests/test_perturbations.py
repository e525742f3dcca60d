"""Perturbation axes on the tabletop world: level 0 is the clean env bit for bit, level 5 changes
what the policy sees or faces, parameters are recorded, model edits are restored."""

from __future__ import annotations

import numpy as np
import pytest

from anchoralign.sim.perturbations import AXES, EpisodeSpec, PerturbationError, corrupt, make_perturbation
from anchoralign.sim.perturbations.language import REPHRASE, REWRITE, LanguageRephrase, parse_instruction
from anchoralign.sim.perturbations.noise import NOISE_TYPES
from anchoralign.sim.tabletop import sample_scene

pytestmark = pytest.mark.mujoco

PERTURBED = [a for a in AXES if a != "clean"]
SEED = 1234


@pytest.fixture(scope="module")
def envs():
    """Two identical envs stepped through the same history, so any difference is the perturbation."""
    from anchoralign.sim.perturbations.tabletop import make_tabletop_env

    # eager frames: the tests keep observations and compare them after the envs moved on
    a, b = make_tabletop_env(max_steps=30, lazy_frames=False), make_tabletop_env(max_steps=30, lazy_frames=False)
    yield a, b
    a.close(), b.close()


def _roll(env, axis, level, episode=0, steps=2):
    obs = [env.reset_episode(EpisodeSpec("pick_place", axis, level, episode, SEED + episode))]
    for _ in range(steps):
        obs.append(env.step(np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))[0])
    return obs


def _same(o1, o2) -> bool:
    return all(
        x.instruction == y.instruction and np.array_equal(x.proprio, y.proprio)
        and x.images.keys() == y.images.keys() and all(np.array_equal(x.images[k], y.images[k]) for k in x.images)
        for x, y in zip(o1, o2)
    )


def test_level0_is_clean_and_level5_changes_every_axis(envs):
    ref, env = envs
    for axis in PERTURBED:
        clean = _roll(ref, "clean", 0)
        zero = _roll(env, axis, 0)
        assert _same(clean, zero), f"{axis} level 0 differs from clean"
        assert env.params == {}, f"{axis} level 0 recorded parameters"
        clean = _roll(ref, "clean", 0)
        five = _roll(env, axis, 5)
        text_changed = five[0].instruction != clean[0].instruction
        scene_changed = env.scene != ref.scene
        pix = max(np.abs(f.images["front"].astype(int) - c.images["front"]).mean() for f, c in zip(five, clean))
        assert text_changed or scene_changed or pix > 1.0, f"{axis} level 5 changed nothing"
        assert env.params, f"{axis} level 5 recorded no parameters"


def test_model_edits_are_restored(envs):
    ref, env = envs
    for axis in ("camera", "lighting", "background"):
        _roll(ref, "clean", 0, steps=0)
        _roll(env, axis, 5, steps=0)
        assert _same(_roll(ref, "clean", 0), _roll(env, "clean", 0)), f"{axis} leaked into the next episode"


def test_what_each_axis_changes(envs):
    ref, env = envs
    clean = _roll(ref, "clean", 0, steps=0)[0]
    # sensor noise: the front frame only, re-sampled every step
    obs = _roll(env, "sensor_noise", 5, steps=0)[0]
    assert np.array_equal(obs.images["wrist"], clean.images["wrist"])
    assert not np.array_equal(obs.images["front"], clean.images["front"])
    # camera: front moves, wrist does not
    obs = _roll(env, "camera", 5, steps=0)[0]
    assert np.array_equal(obs.images["wrist"], clean.images["wrist"]) and env.params["mode"] in (
        "azimuth", "elevation", "distance", "jitter")
    # object swap: instruction still names the original; the target looks different
    obs = _roll(env, "object_swap", 5, steps=0)[0]
    assert obs.instruction == clean.instruction
    assert env.scene.target_object != ref.scene.target_object
    # held-out target: the instruction names a held-out colour or shape
    from anchoralign.sim.tabletop import HELDOUT_COLOURS, HELDOUT_SHAPES

    obs = _roll(env, "heldout_target", 3, steps=0)[0]
    t = env.scene.target_object
    assert t.colour in HELDOUT_COLOURS and t.shape in HELDOUT_SHAPES and f"{t.colour} {t.shape}" in obs.instruction
    # robot init: joint offset of norm 0.1 L on top of the scene's own noise
    obs = _roll(env, "robot_init", 5, steps=0)[0]
    assert env.params["norm"] == pytest.approx(0.5)
    assert np.abs(obs.proprio[:3] - clean.proprio[:3]).max() > 0.01  # the hand starts elsewhere
    # position swap: the target sits where its partner was
    _roll(env, "position_swap", 1, steps=0)
    partner = env.params["partner"]
    old = {o.name: o.xy for o in ref.scene.objects}
    assert env.scene.target_object.xy == old[partner]
    # clutter: 2L more objects (as many as fit)
    _roll(env, "clutter", 2, steps=0)
    assert len(env.scene.objects) == len(ref.scene.objects) + len(env.params["added"]) and len(env.params["added"]) >= 3


def test_scene_axes_are_reproducible_and_vary_by_episode(envs):
    _, env = envs
    _roll(env, "layout", 4, episode=1, steps=0)
    p1, s1 = env.params, env.scene
    _roll(env, "layout", 4, episode=1, steps=0)
    assert env.params == p1 and env.scene == s1
    scenes = set()
    for ep in range(3):
        _roll(env, "object_swap", 3, episode=ep, steps=0)
        scenes.add(env.scene)
    assert len(scenes) == 3


def test_robot_init_norms_by_level():
    scene = sample_scene(0)
    for level in range(1, 6):
        p = make_perturbation("robot_init", level, 0)
        s = p.apply_scene(scene, np.random.default_rng(level))
        dq = np.asarray(s.robot_noise) - np.asarray(scene.robot_noise)
        assert np.linalg.norm(dq) == pytest.approx(0.1 * level)


def test_language_forms():
    text = "pick up the green mug and place it on the plate"
    for table in (REPHRASE, REWRITE):
        assert set(table) == {1, 2, 3, 4, 5}
        for level, forms in table.items():
            assert len(forms) >= 3 and len(set(forms)) == len(forms)
    seen = set()
    for seed in range(30):
        out = make_perturbation("language_rephrase", 2).apply_instruction(text, np.random.default_rng(seed))
        assert "green mug" in out and out != text
        seen.add(out)
    assert len(seen) >= 3
    fn = make_perturbation("language_rewrite", 5).apply_instruction(text, np.random.default_rng(0))
    assert "mug" not in fn and "green" in fn  # functional description: the shape is not named
    assert parse_instruction("pick up the red cube and place it on the black plate").plate_colour == "black"
    with pytest.raises(PerturbationError, match="cannot parse"):
        LanguageRephrase(1).apply_instruction("open the drawer", np.random.default_rng(0))


def test_noise_types_severities_and_resampling():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:64, 0:64]
    img = np.stack([(xx * 4) % 256, (yy * 4) % 256, ((xx // 8 + yy // 8) % 2) * 255], -1).astype(np.uint8)
    for kind in NOISE_TYPES:
        d1 = np.abs(corrupt(img, kind, 1, rng).astype(int) - img).mean()
        d10 = np.abs(corrupt(img, kind, 10, rng).astype(int) - img).mean()
        assert d10 > d1 > 0, f"{kind}: severity 10 ({d10:.2f}) should exceed severity 1 ({d1:.2f})"
    p = make_perturbation("sensor_noise", 3, types=["gaussian_noise"])
    a, b = p.apply_step(img, 0, rng), p.apply_step(img, 1, rng)
    assert not np.array_equal(a, b) and p.params["severity"] in (5, 6)
    with pytest.raises(ValueError, match="unknown noise types"):
        make_perturbation("sensor_noise", 1, types=["snow"])


def test_bad_axis_and_level():
    with pytest.raises(PerturbationError, match="unknown perturbation axis 'warp'"):
        make_perturbation("warp", 1)
    for bad in (6, -1, 2.5, True):
        with pytest.raises(PerturbationError, match="level must be an integer"):
            make_perturbation("camera", bad)
    with pytest.raises(PerturbationError, match="only level 0"):
        make_perturbation("clean", 1)
