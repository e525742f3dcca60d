"""Meta-World has no native text (docs/design.md §7.5): one instruction and three paraphrases per task."""

from __future__ import annotations

MT10 = (
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3",
    "drawer-close-v3", "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
)

INSTRUCTIONS: dict[str, tuple[str, tuple[str, str, str]]] = {
    "reach-v3": ("reach the goal position", ("move the gripper to the goal", "go to the target point", "bring your hand to the goal")),
    "push-v3": ("push the puck to the goal", ("slide the puck onto the goal", "shove the puck to the target", "move the puck to the goal by pushing it")),
    "pick-place-v3": ("pick up the puck and place it at the goal", ("grab the puck and put it on the goal", "lift the puck and set it down at the target", "move the puck to the goal")),
    "door-open-v3": ("open the door", ("pull the door open", "swing the door open", "get the door open")),
    "drawer-open-v3": ("open the drawer", ("pull the drawer out", "slide the drawer open", "get the drawer open")),
    "drawer-close-v3": ("close the drawer", ("push the drawer shut", "slide the drawer closed", "shut the drawer")),
    "button-press-topdown-v3": ("press the button from the top", ("push the button down", "press down on the button", "hit the button from above")),
    "peg-insert-side-v3": ("insert the peg into the hole", ("put the peg in the hole from the side", "push the peg into the slot", "slide the peg into the hole")),
    "window-open-v3": ("open the window", ("slide the window open", "push the window to open it", "get the window open")),
    "window-close-v3": ("close the window", ("slide the window shut", "push the window closed", "shut the window")),
    "button-press-v3": ("press the button", ("push the button", "hit the button", "press the button in front of you")),
    "door-close-v3": ("close the door", ("push the door shut", "swing the door closed", "shut the door")),
    "coffee-push-v3": ("push the mug under the coffee machine", ("slide the mug below the coffee machine", "move the cup under the machine", "shove the mug to the coffee machine")),
    "plate-slide-v3": ("slide the plate into the goal", ("push the plate into the target", "shove the plate to the goal", "move the plate into the net")),
}


def instruction(task: str) -> str:
    if task not in INSTRUCTIONS:
        return task.removesuffix("-v3").replace("-", " ")
    return INSTRUCTIONS[task][0]


def paraphrases(task: str) -> tuple[str, ...]:
    return INSTRUCTIONS[task][1] if task in INSTRUCTIONS else (instruction(task),)
