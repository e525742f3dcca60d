"""Prompt layouts of the backbones (docs/design.md §6.2).

`qwen` is VLA-Adapter's Qwen chat layout with its system prompt, ending in
"<|im_start|>assistant\\n" (the trimmed training prompt equals the eval prompt). `plain` is the
same structure for the tiny word-level tokenizer: no newlines, no system turn (shorter sequences
on a CPU), the same user turn and the same generation prompt.
"""

from __future__ import annotations

from dataclasses import dataclass

QWEN_SYSTEM_PROMPT = "You are Qwen, created by Alibaba Cloud. You are a helpful assistant."
ACTION_QUESTION = "What action should the robot take to {instruction}?"


@dataclass(frozen=True)
class PromptTemplate:
    style: str = "plain"  # "plain" (tiny word-level tokenizer) or "qwen" (Qwen2 BPE tokenizer)
    system_prompt: str | None = None  # "qwen" only; None -> QWEN_SYSTEM_PROMPT
    end_token: str = "<|im_end|>"

    def __post_init__(self):
        if self.style not in ("plain", "qwen"):
            raise ValueError(f"prompt style must be 'plain' or 'qwen', got {self.style!r}")

    def user_turn(self, text: str) -> str:
        """The prompt up to and including the generation prompt for the assistant's answer."""
        if self.style == "qwen":
            sys = self.system_prompt or QWEN_SYSTEM_PROMPT
            return (
                f"<|im_start|>system\n{sys}<|im_end|>\n"
                f"<|im_start|>user\n{text}<|im_end|>\n<|im_start|>assistant\n"
            )
        return f"<|im_start|> user {text} <|im_end|> <|im_start|> assistant"

    def action_prompt(self, instruction: str) -> str:
        # VLA-Adapter lower-cases the instruction (prompter: lang.lower()).
        return self.user_turn(ACTION_QUESTION.format(instruction=instruction.strip().lower().rstrip(".")))

    def question_prompt(self, question: str) -> str:
        return self.user_turn(question.strip())

    def answer_text(self, answer: str) -> str:
        """What the assistant writes for `answer`, ending with the end-of-turn token."""
        sep = "" if self.style == "qwen" else " "
        return f"{answer.strip()}{sep}{self.end_token}"
