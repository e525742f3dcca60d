"""Colours, shapes and the words of the tabletop world.

The vocabulary is split: TRAIN_* attributes are the targets of action demos; HELDOUT_* ones are
never targets in split="train" scenes (they may appear as distractors, and they appear in the VQA
corpus), so a policy's grounding of "pink" or "ball" can only come from the VLM (the paper's
"pink mug" test).
"""

from __future__ import annotations

import re

# name -> RGBA; chosen to stay distinguishable at 64x64 under the default lighting.
COLOUR_RGBA: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.10, 0.10, 1.0),
    "green": (0.10, 0.70, 0.15, 1.0),
    "blue": (0.10, 0.25, 0.90, 1.0),
    "yellow": (0.95, 0.85, 0.10, 1.0),
    "orange": (1.00, 0.50, 0.00, 1.0),
    "purple": (0.50, 0.10, 0.70, 1.0),
    "white": (0.95, 0.95, 0.95, 1.0),
    "black": (0.08, 0.08, 0.08, 1.0),
    "brown": (0.45, 0.25, 0.08, 1.0),
    "pink": (1.00, 0.45, 0.75, 1.0),
    "cyan": (0.10, 0.85, 0.90, 1.0),
}
COLOURS: tuple[str, ...] = tuple(COLOUR_RGBA)
HELDOUT_COLOURS: tuple[str, ...] = ("pink", "cyan")
TRAIN_COLOURS: tuple[str, ...] = tuple(c for c in COLOURS if c not in HELDOUT_COLOURS)

SHAPES: tuple[str, ...] = ("mug", "cube", "bowl", "can", "ball")
HELDOUT_SHAPES: tuple[str, ...] = ("ball",)
TRAIN_SHAPES: tuple[str, ...] = tuple(s for s in SHAPES if s not in HELDOUT_SHAPES)

# Plates are named by colour only when a scene has more than one.
PLATE_RGBA: dict[str, tuple[float, float, float, float]] = {
    "grey": (0.62, 0.62, 0.62, 1.0),
    "white": (0.97, 0.97, 0.97, 1.0),
    "black": (0.12, 0.12, 0.12, 1.0),
}
PLATE_COLOURS: tuple[str, ...] = tuple(PLATE_RGBA)

# The one home of the direction words, in the project's class order (docs/design.md, "The method"), and of
# the Scatter control's words: the objectives, the tokenizer and the diagnostics import them from here.
DIRECTION_WORDS: tuple[str, ...] = ("forward", "backward", "left", "right", "up", "down")
SCATTER_WORDS: tuple[str, ...] = ("purple", "seven", "today", "music", "tree", "math")

NUMBER_WORDS: tuple[str, ...] = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight")

_TOKEN_RE = re.compile(r"[a-z]+|[0-9]+|[^\sa-z0-9]")


def tokenize_words(text: str) -> list[str]:
    """Lower-case words with punctuation split off: "Is it red?" -> ["is", "it", "red", "?"]."""
    return _TOKEN_RE.findall(text.lower())


def instruction_for(colour: str, shape: str, plate_colour: str | None = None) -> str:
    """The instruction template; `plate_colour` is given only when the scene has several plates."""
    plate = f"the {plate_colour} plate" if plate_colour else "the plate"
    return f"pick up the {colour} {shape} and place it on {plate}"
