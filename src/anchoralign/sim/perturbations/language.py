"""Language axes: LIBERO-PRO's paraphrases and LIBERO-Plus's rewrites, for the tabletop templates.

`language_rephrase` (PRO "semantic"): hand-written paraphrases of the template, at least 3 per level;
the level is how far the paraphrase moves from the template's wording (1: one verb swapped ...
5: an indirect goal statement). `language_rewrite` (Plus "language"): 1 synonyms for the nouns,
2 polite, 3 verbose, 4 context-added, 5 functional descriptions that no longer name the shape.
Goal, scene and init state are unchanged; only the text the policy reads differs.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .base import Perturbation, PerturbationError

_TEMPLATE = re.compile(r"^pick up the (?P<colour>\w+) (?P<shape>\w+) and place it on (?P<plate>the(?: \w+)? plate)$")


@dataclass(frozen=True)
class Slots:
    colour: str
    shape: str
    plate: str  # "the plate" or "the grey plate"

    @property
    def obj(self) -> str:
        return f"{self.colour} {self.shape}"

    @property
    def plate_colour(self) -> str | None:
        parts = self.plate.split()
        return parts[1] if len(parts) == 3 else None


def parse_instruction(text: str) -> Slots:
    m = _TEMPLATE.match(text.strip().lower())
    if m is None:
        raise PerturbationError(
            f"language perturbation: cannot parse {text!r}; it expects the tabletop template "
            "'pick up the <colour> <shape> and place it on the [<colour>] plate'"
        )
    return Slots(m["colour"], m["shape"], m["plate"])


# {o}: "green mug", {p}: "the plate"
REPHRASE: dict[int, tuple[str, ...]] = {
    1: ("lift the {o} and place it on {p}", "pick up the {o} and put it on {p}", "pick up the {o} and set it on {p}"),
    2: ("put the {o} on {p}", "place the {o} on {p}", "move the {o} onto {p}"),
    3: ("the {o} goes on {p}", "onto {p}, place the {o}", "{p} is where the {o} should go"),
    4: ("grab the {o} and set it down on {p}", "take the {o} and drop it onto {p}", "transfer the {o} to {p}"),
    5: (
        "make sure the {o} ends up on {p}",
        "relocate the {o} so that it rests on {p}",
        "get the {o} off the table and onto {p}",
    ),
}

SYNONYM = {"mug": "cup", "cube": "block", "bowl": "dish", "can": "tin", "ball": "sphere"}
FUNCTION = {
    "mug": "container you drink coffee from",
    "cube": "block with six square faces",
    "bowl": "round dish you eat soup from",
    "can": "cylinder that soda comes in",
    "ball": "round toy you can throw",
}

REWRITE: dict[int, tuple[str, ...]] = {
    1: ("pick up the {c} {syn} and place it on {p}", "lift the {c} {syn} and put it on {p}",
        "take the {c} {syn} and set it on {p}"),
    2: ("could you please pick up the {o} and place it on {p}?", "please put the {o} on {p}, thank you",
        "would you mind moving the {o} onto {p}?"),
    3: (
        "reach over to the table, pick up the {o} with your gripper, carry it across and gently place it on {p}",
        "find the {o} among the objects on the table, grasp it firmly, lift it up and put it down on {p}",
        "move your arm to the {o}, close the gripper around it, raise it and lower it onto {p}",
    ),
    4: (
        "the table needs tidying: pick up the {o} and place it on {p}, carefully making sure not to disturb the others",
        "we are setting the table for dinner, so please put the {o} on {p} without knocking anything over",
        "before you finish for the day, move the {o} onto {p} and leave the other things where they are",
    ),
    5: (
        "pick up the {c} {fn} and place it on {pf}",
        "could you take the {c} {fn} and set it down on {pf}?",
        "find the {c} {fn}, lift it and put it on {pf}, leaving everything else alone",
    ),
}


def _plate_function(s: Slots) -> str:
    c = s.plate_colour
    return f"the flat {c} dish" if c else "the flat round dish"


class LanguageRephrase(Perturbation):
    axis: ClassVar[str] = "language_rephrase"
    hooks = frozenset({"instruction"})
    table = REPHRASE

    def _fill(self, form: str, s: Slots) -> str:
        return form.format(
            o=s.obj, p=s.plate, c=s.colour, syn=SYNONYM.get(s.shape, s.shape),
            fn=FUNCTION.get(s.shape, s.shape), pf=_plate_function(s),
        )

    def _instruction(self, text: str, rng: np.random.Generator, scene: Any) -> str:
        s = parse_instruction(text)
        forms = self.table[self.level]
        i = int(rng.integers(len(forms)))
        self.params.update(form=i)
        return self._fill(forms[i], s)


class LanguageRewrite(LanguageRephrase):
    axis: ClassVar[str] = "language_rewrite"
    table = REWRITE
