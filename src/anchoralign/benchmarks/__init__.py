"""Benchmarks: scripts that measure and print a table (`python -m anchoralign.benchmarks.<name>`)."""

from __future__ import annotations

from collections.abc import Sequence


def parse_arms(text: str, known: Sequence[str]) -> list[str]:
    """`--arms a,b,...` -> the arm names, in order; an unknown one exits naming it and the choices."""
    arms = [a for a in text.split(",") if a]
    bad = [a for a in arms if a not in known]
    if bad or not arms:
        raise SystemExit(f"unknown arm(s) {bad or [text]}; choose from {list(known)}")
    return arms
