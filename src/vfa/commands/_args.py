"""Argument types shared by the subcommands (argparse ``type=`` callables with checked ranges)."""

from __future__ import annotations

import argparse
import json
from typing import Any


def vec3(text: str) -> tuple[float, float, float]:
    """A non-zero 3-vector written ``'x,y,z'`` (or space separated)."""
    parts = [p for p in text.replace(",", " ").split() if p]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers like '0,0,1', got {text!r}")
    vec = tuple(float(p) for p in parts)
    if sum(v * v for v in vec) == 0:
        raise argparse.ArgumentTypeError("must be a non-zero vector")
    return vec


def _number(cast, text: str):
    try:
        return cast(text)
    except ValueError:
        what = "an integer" if cast is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def int_range(lo: int, hi: int | None = None, even: bool = False):
    """An integer in ``[lo, hi]`` (no upper bound when ``hi`` is None); ``even``: and even
    (H.264 colour planes)."""

    def parse(text: str) -> int:
        value = _number(int, text)
        if value < lo or (hi is not None and value > hi):
            bound = f"between {lo} and {hi}" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        if even and value % 2:
            raise argparse.ArgumentTypeError(f"must be even (H.264 colour), got {value}")
        return value

    return parse


def float_range(lo: float, hi: float, unit: str = ""):
    """A float in ``[lo, hi]``; ``unit`` only names it in the message."""

    def parse(text: str) -> float:
        value = _number(float, text)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be between {lo:g} and {hi:g}{unit}, got {value}")
        return value

    return parse


def key_value(text: str) -> tuple[str, Any]:
    """``'key=value'`` as ``(key, value)``, the value parsed as JSON when it parses (``null``,
    ``[0.6,5]``, ``false``), else kept as the string."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value
