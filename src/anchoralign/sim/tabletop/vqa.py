"""Questions, answers and captions about tabletop scenes (the tiny VLM's pretraining corpus).

Spatial words use the robot's frame, the same frame as the action convention (docs/design.md §4):
  left / right     = +y / -y            ("left of" = larger y)
  forward/backward = +x / -x            ("in front of" = larger x, further from the robot base;
                                         "behind" = smaller x, nearer the robot)
  up / down        = +z / -z            (questions relating the gripper to an object)
"which way is A from B?" answers the dominant axis of A - B, asked only when that axis exceeds the
others by a factor of 1.5 and 4 cm, so answers are unambiguous.

The Scatter control's words get non-motion meanings: "purple" is a colour, "seven" a count (VQA
scenes hold up to seven objects) and a number ("what number comes after six?"), and
"today", "music", "tree", "math" answer fixed general-knowledge word questions (qtype "word").
Every answer is one or two words (exact-match scoring) except qtype "caption", a sentence.

Grounding questions teach "where" before "which is left of which": "where is the red mug ?" is
answered with the cell of a 3 x 3 grid over the VQA region ("front left", "middle centre", ...),
asked only when the object is at least `GRID_MARGIN` from a cell border. Two question types use the
language-action diagnostic's own templates (`T_TASK_DIRECTION`, `T_TASK_DONE`, which
`analysis.diagnostic_labels` asks), so a VLM pretrained here answers them in words that parse:
"task_direction" answers the scripted expert's next motion towards the task's object (over it along
the dominant horizontal axis, then down), "task_done" whether the task's object already rests on the plate.
"""

from __future__ import annotations

import math
import string
from dataclasses import dataclass

import numpy as np

from .scene import (
    PLATE_RADIUS,
    SCALE_RANGE,
    SHAPE_GEOMETRY,
    TABLE_TOP_Z,
    VQA_REGION,
    ObjectSpec,
    PlateSpec,
    SceneSpec,
    as_rng,
    place_footprints,
)
from .vocabulary import COLOURS, DIRECTION_WORDS, NUMBER_WORDS, SHAPES, instruction_for

QTYPES = ("colour", "shape", "count", "exist", "where", "relation", "on", "direction", "gripper", "task_direction",
          "task_done", "word", "caption")
PLURAL = {s: s + "s" for s in SHAPES}
RELATIONS = {  # phrase -> (axis, sign)
    "left of": (1, +1),
    "right of": (1, -1),
    "in front of": (0, +1),
    "behind": (0, -1),
}
AXIS_WORDS = {(0, +1): "forward", (0, -1): "backward", (1, +1): "left", (1, -1): "right", (2, +1): "up", (2, -1): "down"}
assert set(AXIS_WORDS.values()) == set(DIRECTION_WORDS)
MARGIN = 0.04  # metres: relations closer than this are not asked
APPROACH_RADIUS = 0.02  # metres: a gripper this near above its object moves down next
DOMINANCE = 1.5

T_COLOUR = ("what colour is the {shape} ?", "which colour is the {shape} ?")
T_SHAPE = ("what shape is the {colour} object ?", "what is the {colour} object ?")
T_COUNT_ALL = ("how many objects are on the table ?",)
T_COUNT_SHAPE = ("how many {plural} are there ?",)
T_COUNT_COLOUR = ("how many {colour} objects are there ?",)
T_EXIST = ("is there a {colour} {shape} ?",)
T_RELATION = ("is the {a} {rel} the {b} ?",)
T_ON_WHAT = ("what is on the plate ?",)
T_ON_YN = ("is the {a} on the plate ?",)
T_DIRECTION = ("which way is the {a} from the {b} ?",)
T_GRIPPER_TO = ("which way is the {a} from the gripper ?", "which way should the gripper move to reach the {a} ?")
T_GRIPPER_FROM = ("which way is the gripper from the {a} ?",)
T_CAPTION = ("describe the scene .",)
T_WHERE = ("where is the {a} ?",)
# The language-action diagnostic's questions (analysis.diagnostic_labels.QUESTIONS reads these two).
T_TASK_DIRECTION = ("The robot's task is: {task}. What direction will the robot move next? "
                    "Answer in one word: forward, backward, left, right, up or down.",)
T_TASK_DONE = ("In this current state do you think the robot has completed the task: {task}? "
               "Answer in one word yes or no.",)
# 3 x 3 grid over VQA_REGION: rows along x (robot's forward axis), columns along y (left = +y)
GRID_ROWS = ("back", "middle", "front")
GRID_COLS = ("right", "centre", "left")
GRID_MARGIN = 0.015  # metres: objects nearer a cell border are not asked about
CAPTION_TAIL = " on the table"
WORD_FACTS: tuple[tuple[str, str], ...] = (
    ("what grows in a forest ?", "tree"),
    ("what has a trunk and leaves ?", "tree"),
    ("what do you hear at a concert ?", "music"),
    ("what does a piano play ?", "music"),
    ("which day is it now ?", "today"),
    ("which day comes before tomorrow ?", "today"),
    ("what subject is about numbers ?", "math"),
    ("what do you study to add numbers ?", "math"),
    ("what colour do red and blue make ?", "purple"),
    ("what colour do red and white make ?", "pink"),
)
T_NEXT_NUMBER = ("what number comes after {number} ?",)
YES, NO, NOTHING = "yes", "no", "nothing"
PER_SCENE = {"colour": 2, "shape": 2, "count": 3, "exist": 2, "where": 3, "relation": 3, "on": 1, "direction": 3,
             "gripper": 2, "task_direction": 1, "task_done": 1, "word": 1, "caption": 1}


@dataclass(frozen=True)
class QA:
    question: str
    answer: str
    qtype: str


def template_texts() -> list[str]:
    """Literal text of every template plus every filler word (for vocabulary.world_words)."""
    fmt = string.Formatter()
    templates = (
        T_COLOUR + T_SHAPE + T_COUNT_ALL + T_COUNT_SHAPE + T_COUNT_COLOUR + T_EXIST + T_RELATION + T_ON_WHAT
        + T_ON_YN + T_DIRECTION + T_GRIPPER_TO + T_GRIPPER_FROM + T_CAPTION + T_NEXT_NUMBER + T_WHERE
        + T_TASK_DIRECTION + T_TASK_DONE
    )
    out = [" ".join(lit for lit, *_ in fmt.parse(t)) for t in templates]
    out += [q + " " + a for q, a in WORD_FACTS]
    out += list(RELATIONS) + list(PLURAL.values()) + [YES, NO, NOTHING, "a", "and", "plate", "gripper", ",", CAPTION_TAIL]
    out += list(GRID_ROWS) + list(GRID_COLS)
    return out


def _count_word(n: int) -> str:
    return NUMBER_WORDS[n] if n < len(NUMBER_WORDS) else str(n)


def sample_vqa_scene(rng_or_seed, n_objects=(2, 7), on_plate_prob: float = 0.5, robot_noise: float = 0.15) -> SceneSpec:
    """A scene for the VQA corpus: any colour or shape (held-out ones included), duplicates allowed,
    up to seven objects, sometimes one resting on the plate, the arm in a randomised pose."""
    rng = as_rng(rng_or_seed)
    lo, hi = n_objects
    for _ in range(100):
        n = int(rng.integers(lo, hi + 1))
        attrs = [(str(rng.choice(COLOURS)), str(rng.choice(SHAPES))) for _ in range(n)]
        scales = [float(rng.uniform(*SCALE_RANGE)) for _ in range(n)]
        on_plate = n >= 2 and rng.random() < on_plate_prob
        placed = attrs[:-1] if on_plate else attrs
        radii = [PLATE_RADIUS] + [SHAPE_GEOMETRY[s].footprint * k for (_, s), k in zip(placed, scales)]
        xy = place_footprints(rng, radii, VQA_REGION, clearance=0.015)
        if xy is None:
            continue
        plate = xy[0]
        obj_xy = xy[1:]
        if on_plate:
            r = float(rng.uniform(0.0, 0.015))
            a = float(rng.uniform(-math.pi, math.pi))
            obj_xy.append((plate[0] + r * math.cos(a), plate[1] + r * math.sin(a)))
        objs = tuple(
            ObjectSpec(c, s, p, float(rng.uniform(-math.pi, math.pi)), k) for (c, s), p, k in zip(attrs, obj_xy, scales)
        )
        noise = tuple(float(v) for v in rng.normal(0.0, robot_noise, size=7))
        return SceneSpec(objs, (PlateSpec(plate),), target=0, split="vqa", robot_noise=noise)
    raise RuntimeError(f"could not place {hi} objects in the VQA region; lower n_objects")


def _on_plate(o: ObjectSpec, plate: PlateSpec) -> bool:
    return math.hypot(o.xy[0] - plate.xy[0], o.xy[1] - plate.xy[1]) < PLATE_RADIUS


def grid_cell(xy) -> str | None:
    """ "front left" etc.: the 3 x 3 cell of VQA_REGION holding `xy`, None within GRID_MARGIN of a border."""
    words = []
    for v, (lo, hi), names in ((xy[0], VQA_REGION[0], GRID_ROWS), (xy[1], VQA_REGION[1], GRID_COLS)):
        edges = np.linspace(lo, hi, 4)
        k = int(np.clip(np.searchsorted(edges, v) - 1, 0, 2))
        if min(abs(v - edges[k]) if k > 0 else np.inf, abs(edges[k + 1] - v) if k < 2 else np.inf) < GRID_MARGIN:
            return None
        words.append(names[k])
    return " ".join(words)


def _next_move(delta: np.ndarray) -> str | None:
    """The scripted expert's first motion towards an object `delta` away from the gripper: over it
    first (the dominant horizontal axis), then down once within APPROACH_RADIUS of above it."""
    if math.hypot(delta[0], delta[1]) < APPROACH_RADIUS:
        return "down" if delta[2] < -MARGIN else None
    return _dominant(np.asarray(delta[:2]))


def _dominant(delta: np.ndarray) -> str | None:
    """Direction word of the dominant axis of `delta`, or None when it is ambiguous."""
    mags = np.abs(delta)
    order = np.argsort(mags)[::-1]
    first, second = mags[order[0]], (mags[order[1]] if len(mags) > 1 else 0.0)
    if first < MARGIN or first < DOMINANCE * second:
        return None
    ax = int(order[0])
    return AXIS_WORDS[(ax, 1 if delta[ax] > 0 else -1)]


def scene_questions(scene: SceneSpec, eef_pos, rng_or_seed, per_scene: dict[str, int] | None = None) -> list[QA]:
    """Question/answer pairs about `scene` (objects at their spec positions, resting) and the gripper at
    `eef_pos` (world metres). At most per_scene[qtype] questions of each type, drawn at random from
    every valid candidate, with yes/no answers balanced."""
    rng = as_rng(rng_or_seed)
    per = dict(PER_SCENE if per_scene is None else per_scene)
    objs = scene.objects
    plate = scene.plates[0]
    names = [o.name for o in objs]
    unique = [i for i, nm in enumerate(names) if names.count(nm) == 1]
    shapes_present = [o.shape for o in objs]
    colours_present = [o.colour for o in objs]
    centre = [np.array([o.xy[0], o.xy[1], TABLE_TOP_Z + o.height / 2]) for o in objs]
    cands: dict[str, list[QA]] = {q: [] for q in QTYPES}

    def pick(seq):
        return seq[int(rng.integers(len(seq)))]

    for s in SHAPES:
        if shapes_present.count(s) == 1:
            o = objs[shapes_present.index(s)]
            cands["colour"].append(QA(pick(T_COLOUR).format(shape=s), o.colour, "colour"))
    for c in COLOURS:
        if colours_present.count(c) == 1:
            o = objs[colours_present.index(c)]
            cands["shape"].append(QA(pick(T_SHAPE).format(colour=c), o.shape, "shape"))
    n_on_table = len(objs)
    cands["count"].append(QA(T_COUNT_ALL[0], _count_word(n_on_table), "count"))
    for s in SHAPES:
        cands["count"].append(QA(T_COUNT_SHAPE[0].format(plural=PLURAL[s]), _count_word(shapes_present.count(s)), "count"))
    for c in COLOURS:
        if c in colours_present or rng.random() < 0.25:  # absent colours: a few "zero" answers
            cands["count"].append(QA(T_COUNT_COLOUR[0].format(colour=c), _count_word(colours_present.count(c)), "count"))
    # exist: half present, half absent (an absent pair shares a colour or shape with the scene when possible)
    present = sorted(set((o.colour, o.shape) for o in objs))
    absent = [(c, s) for c in COLOURS for s in SHAPES if (c, s) not in present]
    near_absent = [a for a in absent if a[0] in colours_present or a[1] in shapes_present] or absent
    yes_q = [QA(T_EXIST[0].format(colour=c, shape=s), YES, "exist") for c, s in present]
    no_q = [QA(T_EXIST[0].format(colour=c, shape=s), NO, "exist") for c, s in near_absent]
    # relations between uniquely named objects (and the plate)
    refs = [(names[i], centre[i][:2]) for i in unique if not _on_plate(objs[i], plate)] + [("plate", np.array(plate.xy))]
    rel_yes, rel_no, dirs = [], [], []
    for ia, (na, pa) in enumerate(refs):
        for ib, (nb, pb) in enumerate(refs):
            if ia == ib:
                continue
            d = pa - pb
            for rel, (ax, sg) in RELATIONS.items():
                if abs(d[ax]) < MARGIN:
                    continue
                qa = QA(T_RELATION[0].format(a=na, rel=rel, b=nb), YES if d[ax] * sg > 0 else NO, "relation")
                (rel_yes if qa.answer == YES else rel_no).append(qa)
            w = _dominant(d)
            if w is not None:
                dirs.append(QA(T_DIRECTION[0].format(a=na, b=nb), w, "direction"))
    on = [i for i, o in enumerate(objs) if _on_plate(o, plate)]
    if on:
        cands["on"].append(QA(T_ON_WHAT[0], names[on[0]], "on"))
    else:
        cands["on"].append(QA(T_ON_WHAT[0], NOTHING, "on"))
    on_yes = [QA(T_ON_YN[0].format(a=names[i]), YES, "on") for i in unique if i in on]
    on_no = [QA(T_ON_YN[0].format(a=names[i]), NO, "on") for i in unique if i not in on]
    eef = np.asarray(eef_pos, float)
    grip = []
    for i in unique:
        w = _dominant(centre[i] - eef)
        if w is not None:
            grip.append(QA(pick(T_GRIPPER_TO).format(a=names[i]), w, "gripper"))
        w = _dominant(eef - centre[i])
        if w is not None:
            grip.append(QA(T_GRIPPER_FROM[0].format(a=names[i]), w, "gripper"))
    cands["gripper"] = grip
    cands["where"] = [QA(T_WHERE[0].format(a=names[i]), w, "where") for i in unique
                      if not _on_plate(objs[i], plate) and (w := grid_cell(objs[i].xy)) is not None]
    # the diagnostic's questions, about the task of fetching one uniquely named object to the plate
    task_dir, done_yes, done_no = [], [], []
    for i in unique:
        task = instruction_for(objs[i].colour, objs[i].shape)
        w = _next_move(centre[i] - eef)
        if w is not None and not _on_plate(objs[i], plate):
            task_dir.append(QA(T_TASK_DIRECTION[0].format(task=task), w, "task_direction"))
        (done_yes if _on_plate(objs[i], plate) else done_no).append(
            QA(T_TASK_DONE[0].format(task=task), YES if _on_plate(objs[i], plate) else NO, "task_done"))
    cands["task_direction"] = task_dir
    fact = WORD_FACTS[int(rng.integers(len(WORD_FACTS)))]
    k = int(rng.integers(len(NUMBER_WORDS) - 1))
    cands["word"] = [QA(fact[0], fact[1], "word"), QA(T_NEXT_NUMBER[0].format(number=NUMBER_WORDS[k]), NUMBER_WORDS[k + 1], "word")]
    cands["caption"] = [QA(T_CAPTION[0], caption(scene), "caption")]

    out: list[QA] = []

    def take(pool: list[QA], n: int) -> None:
        """n questions, each drawn by first picking one of the pool's distinct answers uniformly:
        flattens the answer distribution (a majority-answer prior scores poorly)."""
        pool = list(pool)
        for _ in range(n):
            if not pool:
                return
            answers = sorted({q.answer for q in pool})
            a = answers[int(rng.integers(len(answers)))]
            idx = [k for k, q in enumerate(pool) if q.answer == a]
            out.append(pool.pop(idx[int(rng.integers(len(idx)))]))

    for q in QTYPES:
        n = per.get(q, 0)
        if q == "exist":
            take(yes_q + no_q, n)
        elif q == "relation":
            take(rel_yes + rel_no, n)
        elif q == "on":
            # a scene with an object on the plate: "what ...? <name>" or "is <it> on ...? yes";
            # otherwise "what ...? nothing" or "is <x> on ...? no": four answer kinds, equally often
            opts = [cands["on"]] + ([on_yes] if on else [on_no])
            for _ in range(n):
                pool = [p for p in opts if p]
                if pool:
                    side = pool[int(rng.integers(len(pool)))]
                    out.append(side.pop(int(rng.integers(len(side)))))
        elif q == "direction":
            take(dirs, n)
        elif q == "task_done":
            # "yes" needs a uniquely named object on the plate (a minority of scenes): a scene without one
            # asks only now and then, so "no" is not the answer to learn
            if done_yes or rng.random() < 0.15:
                take(done_yes + done_no, n)
        else:
            take(cands[q], n)
    return out


def caption(scene: SceneSpec) -> str:
    """Objects from the robot's left to its right: "a red mug , a pink ball and a blue cube on the table"."""
    order = sorted(range(len(scene.objects)), key=lambda i: -scene.objects[i].xy[1])
    parts = [f"a {scene.objects[i].name}" for i in order]
    body = parts[0] if len(parts) == 1 else " , ".join(parts[:-1]) + " and " + parts[-1]
    return body + CAPTION_TAIL
