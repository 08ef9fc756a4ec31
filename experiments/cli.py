"""Argument types shared by every command line of ``experiments`` (one meaning of ``--seeds`` everywhere)."""

from __future__ import annotations

import argparse
import ast
import math
import re
from typing import Any

__all__ = ["count", "seed_list", "path_values", "strict_json", "plain"]


def count(minimum: int):
    """An argparse type: an int >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {v}")
        return v

    return parse


def seed_list(text: str) -> tuple[int, ...]:
    """An argparse type for ``--seeds``: seeds as a comma-separated list of
    ints and inclusive ranges, ``"0,1,2"``, ``"0-4"``, ``"3"`` (seed 3 alone),
    ``"0-2,7"``; no repeats."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        try:
            if dash and lo:
                a, b = int(lo), int(hi)
                if b < a:
                    raise argparse.ArgumentTypeError(f"range {part!r} runs backwards")
                seeds.extend(range(a, b + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected seeds like 0,1,2 or 0-4, got {text!r}") from None
    if any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"seeds must be >= 0, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"a seed is repeated in {text!r}")
    return tuple(seeds)


def path_values(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``PATH=VALUE`` strings (``--set``) as ``presets.overlay`` changes: each
    VALUE a Python literal, a bare word a string. Raises ValueError naming
    an item that is not ``PATH=VALUE``."""
    changes = {}
    for item in items:
        path, eq, text = item.partition("=")
        if not eq or not path:
            raise ValueError(f"expects PATH=VALUE, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        changes[path.strip()] = value
    return changes


def strict_json(obj: Any) -> Any:
    """``obj`` with every non-finite float as None, so the JSON written is
    standard (``NaN`` / ``Infinity`` are not JSON)."""
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def plain(doc: str | None) -> str:
    """A module docstring for ``--help``: reST roles and literals as plain
    text (``:func:`x``` and ````x```` -> ``x``)."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", doc or "")
    return re.sub(r"``([^`]+)``", r"\1", text)
