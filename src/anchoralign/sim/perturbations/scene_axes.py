"""Axes that edit the tabletop `SceneSpec` before the scene is built (more robust than runtime edits:
new sizes recompile, new bodies get collision, positions start at rest).

- object_swap (LIBERO-PRO "object"): the target is recoloured and/or resized; the instruction still
  names the original (`instruction_from = "clean"`).
- position_swap (LIBERO-PRO "swap"): the target's place is exchanged with another object's (and, at
  level 5, the plate's with a distractor's).
- layout (LIBERO-Plus "layout"): L distractors at free spots, or the target shifted by 3L cm.
- robot_init (LIBERO-Plus "robot"): arm joint offsets Δq = 0.1·L·u, u uniform on the unit sphere.
- heldout_target (the paper's "pink mug"): the target gets a colour/shape never seen in the demos.
- clutter (the paper's real-robot clutter test): 2L extra objects packed around target and plate.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from .base import Perturbation, PerturbationError, unit_sphere


def _tabletop():
    from anchoralign.sim.tabletop import scene as sc
    from anchoralign.sim.tabletop import vocabulary as vocab

    return sc, vocab


def _items(scene) -> list[tuple[tuple[float, float], float]]:
    """(xy, footprint radius) of every object and plate."""
    sc, _ = _tabletop()
    out = [(tuple(o.xy), o.footprint) for o in scene.objects]
    out += [(tuple(p.xy), sc.PLATE_RADIUS) for p in scene.plates]
    return out


def _free(xy, r, items, clearance, region) -> bool:
    (x0, x1), (y0, y1) = region
    if not (x0 + r <= xy[0] <= x1 - r and y0 + r <= xy[1] <= y1 - r):
        return False
    return all(math.hypot(xy[0] - q[0], xy[1] - q[1]) >= r + rq + clearance for q, rq in items)


def find_free_spot(rng, r, items, region, clearance=0.02, tries=400, near=None, near_radius=0.12):
    """A collision-free xy for a footprint of radius r, optionally within near_radius of `near`."""
    (x0, x1), (y0, y1) = region
    for _ in range(tries):
        if near is None:
            p = (float(rng.uniform(x0 + r, x1 - r)), float(rng.uniform(y0 + r, y1 - r)))
        else:
            a, d = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, near_radius)
            p = (float(near[0] + d * math.cos(a)), float(near[1] + d * math.sin(a)))
        if _free(p, r, items, clearance, region):
            return p
    return None


def add_objects(scene, rng, n, pick, clearance=0.02, scale=1.0, anchors=()):
    """Append up to n objects at collision-free spots (near `anchors` in turn when given).
    pick(i, taken) -> (colour, shape), or None to skip slot i. Returns (scene, added names)."""
    sc, _ = _tabletop()
    items, objs, added = _items(scene), list(scene.objects), []
    for i in range(n):
        a = pick(i, {(o.colour, o.shape) for o in objs})
        if a is None:
            continue
        c, s = a
        r = sc.SHAPE_GEOMETRY[s].footprint * scale
        xy = None
        if anchors:
            xy = find_free_spot(rng, r, items, sc.VQA_REGION, clearance, near=anchors[i % len(anchors)], near_radius=0.16)
        if xy is None:
            xy = find_free_spot(rng, r, items, sc.VQA_REGION, clearance)
        if xy is None:
            break  # the table is full
        objs.append(sc.ObjectSpec(c, s, xy, float(rng.uniform(-math.pi, math.pi)), scale))
        items.append((xy, r))
        added.append(f"{c} {s}")
    return scene.replace(objects=tuple(objs)), added


class SceneAxis(Perturbation):
    hooks = frozenset({"scene"})
    instruction_from: ClassVar[str] = "perturbed"  # "clean": the instruction still names the original


def _distractor_attrs(rng, pool_colours, pool_shapes, avoid: set):
    for _ in range(100):
        a = (str(rng.choice(pool_colours)), str(rng.choice(pool_shapes)))
        if a not in avoid:
            return a
    raise PerturbationError("could not draw a distractor that differs from the target")


def _taken(scene) -> set:
    return {(o.colour, o.shape) for o in scene.objects}


class ObjectSwap(SceneAxis):
    """Levels: 1-2 resize (×1∓0.1L), 3 recolour, 4 recolour + ×0.85/1.15, 5 recolour + ×0.7/1.3."""

    axis: ClassVar[str] = "object_swap"
    instruction_from = "clean"

    def _scene(self, scene, rng):
        _, vocab = _tabletop()
        t = scene.target_object
        colour, scale = t.colour, t.scale
        if self.level >= 3:
            others = {(o.colour, o.shape) for i, o in enumerate(scene.objects) if i != scene.target}
            choices = [c for c in vocab.TRAIN_COLOURS if c != t.colour and (c, t.shape) not in others]
            colour = str(rng.choice(choices))
        mag = {1: 0.1, 2: 0.2, 3: 0.0, 4: 0.15, 5: 0.3}[self.level]
        if mag:
            sign = 1.0 if rng.random() < 0.5 else -1.0
            scale = float(np.clip(t.scale * (1 + sign * mag), 0.5, 1.5))
        new = t.__class__(colour, t.shape, t.xy, t.yaw, scale)
        objs = list(scene.objects)
        objs[scene.target] = new
        self.params.update(original=t.name, colour=colour, scale=round(scale, 4), scale_from=round(t.scale, 4))
        return scene.replace(objects=tuple(objs))


class PositionSwap(SceneAxis):
    """Level 1-2: with a random other object; 3-4: with the object farthest from the target;
    5: that, and the plate trades places with a remaining object (or mirrors in y)."""

    axis: ClassVar[str] = "position_swap"

    def _scene(self, scene, rng):
        objs = list(scene.objects)
        ti = scene.target
        others = [i for i in range(len(objs)) if i != ti]
        if not others:
            raise PerturbationError("position_swap needs a scene with at least two objects")
        if self.level <= 2:
            j = int(rng.choice(others))
        else:
            tx, ty = objs[ti].xy
            j = max(others, key=lambda i: math.hypot(objs[i].xy[0] - tx, objs[i].xy[1] - ty))
        objs[ti], objs[j] = objs[ti].__class__(objs[ti].colour, objs[ti].shape, objs[j].xy, objs[ti].yaw, objs[ti].scale), \
            objs[j].__class__(objs[j].colour, objs[j].shape, objs[ti].xy, objs[j].yaw, objs[j].scale)
        self.params.update(partner=objs[j].name)
        plates = list(scene.plates)
        if self.level == 5:
            rest = [i for i in others if i != j]
            p = plates[scene.target_plate]
            if rest:
                k = int(rng.choice(rest))
                o = objs[k]
                plates[scene.target_plate] = p.__class__(o.xy, p.colour)
                objs[k] = o.__class__(o.colour, o.shape, p.xy, o.yaw, o.scale)
                self.params.update(plate_partner=o.name)
            else:
                plates[scene.target_plate] = p.__class__((p.xy[0], -p.xy[1]), p.colour)
                self.params.update(plate_partner="mirror_y")
        swapped = scene.replace(objects=tuple(objs), plates=tuple(plates))
        # Footprints differ, so a swap can bring two items too close: verify, else keep the centres
        # but report it (the env's own settling resolves mild overlap).
        self.params["min_gap"] = round(_min_gap(swapped), 4)
        return swapped


def _min_gap(scene) -> float:
    items = _items(scene)
    gaps = [math.hypot(a[0][0] - b[0][0], a[0][1] - b[0][1]) - a[1] - b[1]
            for i, a in enumerate(items) for b in items[i + 1:]]
    return min(gaps) if gaps else 1.0


class Layout(SceneAxis):
    """mode "mixed" (default: alternates per episode), "distractors" or "shift"."""

    axis: ClassVar[str] = "layout"

    def _scene(self, scene, rng):
        mode = self.options.get("mode", "mixed")
        if mode == "mixed":
            mode = "distractors" if rng.random() < 0.5 else "shift"
        if mode == "distractors":
            return self._distractors(scene, rng, self.level)
        if mode == "shift":
            return self._shift(scene, rng, 0.03 * self.level)
        raise PerturbationError(f"layout mode must be mixed, distractors or shift, got {mode!r}")

    def _distractors(self, scene, rng, k):
        _, vocab = _tabletop()
        scene, added = add_objects(scene, rng, k, lambda i, taken: _distractor_attrs(rng, vocab.COLOURS, vocab.SHAPES, taken))
        self.params.update(mode="distractors", added=added, requested=k)
        return scene

    def _shift(self, scene, rng, dist):
        sc, _ = _tabletop()
        t = scene.target_object
        items = [it for i, it in enumerate(_items(scene)) if i != scene.target]
        best = None
        for _ in range(64):
            a = rng.uniform(-math.pi, math.pi)
            xy = (t.xy[0] + dist * math.cos(a), t.xy[1] + dist * math.sin(a))
            if _free(xy, t.footprint, items, 0.015, sc.VQA_REGION):
                best = (xy, a)
                break
        if best is None:  # keep the magnitude, accept contact risk, but stay on the table
            a = rng.uniform(-math.pi, math.pi)
            (x0, x1), (y0, y1) = sc.VQA_REGION
            best = ((float(np.clip(t.xy[0] + dist * math.cos(a), x0, x1)),
                     float(np.clip(t.xy[1] + dist * math.sin(a), y0, y1))), a)
        xy, a = best
        objs = list(scene.objects)
        objs[scene.target] = t.__class__(t.colour, t.shape, (float(xy[0]), float(xy[1])), t.yaw, t.scale)
        self.params.update(mode="shift", distance=dist, angle=round(float(a), 4), xy=[round(v, 4) for v in xy])
        return scene.replace(objects=tuple(objs))


class RobotInit(SceneAxis):
    """Δq = 0.1·L·u added to the scene's init joint offsets (the env applies them after its reset)."""

    axis: ClassVar[str] = "robot_init"

    def _scene(self, scene, rng):
        base = np.zeros(7) if not scene.robot_noise else np.asarray(scene.robot_noise, dtype=float)
        dq = 0.1 * self.level * unit_sphere(rng, 7)
        self.params.update(dq=[round(float(v), 5) for v in dq], norm=round(float(np.linalg.norm(dq)), 5))
        return scene.replace(robot_noise=tuple(float(v) for v in base + dq))


class HeldoutTarget(SceneAxis):
    """The target takes a held-out attribute; the instruction names it ("the pink mug").
    1: held-out colour; 2: held-out shape; 3: both; 4: held-out colour and a distractor of the same
    shape in a train colour; 5: both held-out and two distractors sharing the colour or the shape."""

    axis: ClassVar[str] = "heldout_target"

    def _scene(self, scene, rng):
        sc, vocab = _tabletop()
        t = scene.target_object
        colour, shape = t.colour, t.shape
        if self.level in (1, 3, 4, 5):
            colour = str(rng.choice(vocab.HELDOUT_COLOURS))
        if self.level in (2, 3, 5):
            shape = str(rng.choice(vocab.HELDOUT_SHAPES))
        objs = list(scene.objects)
        objs[scene.target] = sc.ObjectSpec(colour, shape, t.xy, t.yaw, t.scale)
        # No other object may match the new name (else the instruction is ambiguous).
        for i, o in enumerate(objs):
            if i != scene.target and (o.colour, o.shape) == (colour, shape):
                alt = [c for c in vocab.TRAIN_COLOURS if (c, o.shape) not in _taken(scene)]
                objs[i] = sc.ObjectSpec(str(rng.choice(alt)), o.shape, o.xy, o.yaw, o.scale)
        scene = scene.replace(objects=tuple(objs), split="heldout")
        lures = []
        if self.level == 4:
            lures = [(str(rng.choice(vocab.TRAIN_COLOURS)), shape)]
        elif self.level == 5:
            lures = [(colour, str(rng.choice(vocab.TRAIN_SHAPES))), (str(rng.choice(vocab.TRAIN_COLOURS)), shape)]
        scene, placed = add_objects(
            scene, rng, len(lures),
            lambda i, taken: None if lures[i] in taken or lures[i] == (colour, shape) else lures[i])
        self.params.update(target=f"{colour} {shape}", original=t.name, lures=placed)
        return scene


class Clutter(SceneAxis):
    """2L extra objects placed near the target and the plate with a tight clearance."""

    axis: ClassVar[str] = "clutter"

    def _scene(self, scene, rng):
        _, vocab = _tabletop()
        anchors = (scene.target_object.xy, scene.plates[scene.target_plate].xy)
        scene, added = add_objects(scene, rng, 2 * self.level,
                                   lambda i, taken: _distractor_attrs(rng, vocab.COLOURS, vocab.SHAPES, taken),
                                   clearance=0.012, scale=0.9, anchors=anchors)
        self.params.update(added=added, requested=2 * self.level)
        return scene
