"""A run's members (variant x seed, ``config.json``'s ``members``): what exists, and selections by variant or index.

A selection that matches nothing raises :class:`SelectionError`, one line listing the run's variants and members.
"""
from __future__ import annotations

from typing import Iterable, Sequence


class SelectionError(ValueError):
    """A ``--variant`` / ``--member`` selection that matches no member; the message lists what the run holds."""


def variants(members: Sequence[dict]) -> list[str]:
    """The variants' names in the run's order."""
    out: list[str] = []
    for m in members:
        if m["variant"] not in out:
            out.append(m["variant"])
    return out


def _ranges(xs: Sequence[int]) -> str:
    xs = sorted(xs)
    if xs and xs == list(range(xs[0], xs[-1] + 1)) and len(xs) > 2:
        return f"{xs[0]}-{xs[-1]}"
    return ", ".join(str(x) for x in xs)


def describe(members: Sequence[dict]) -> str:
    """``full: members 0-2 (seeds 0-2); no_gate: members 3-5 (seeds 0-2)``."""
    parts = []
    for v in variants(members):
        mine = [m for m in members if m["variant"] == v]
        parts.append(f"{v}: member{'s' if len(mine) > 1 else ''} {_ranges([m['member'] for m in mine])} "
                     f"(seed{'s' if len(mine) > 1 else ''} {_ranges([m['seed_index'] for m in mine])})")
    return "; ".join(parts)


def label(m: dict) -> str:
    """``no_gate, seed 1 (member 4)``."""
    return f"{m['variant']}, seed {m['seed_index']} (member {m['member']})"


def select(members: Sequence[dict], variant: str | Iterable[str] | None = None,
           member: int | Iterable[int] | None = None,
           where: str = "the run") -> list[dict]:
    """The members of the named variants and/or indices (both given: those in both), in the run's order.
    An unknown name or index, or an empty result, raises SelectionError naming it and listing what exists."""
    variant = None if variant is None else [variant] if isinstance(variant, str) else list(variant)
    member = None if member is None else [member] if isinstance(member, int) else list(member)
    have = describe(members)
    if variant is not None:
        unknown = [v for v in variant if v not in variants(members)]
        if unknown:
            raise SelectionError(f"{where} has no variant {', '.join(repr(v) for v in unknown)}; it holds {have}")
    if member is not None:
        ids = {m["member"] for m in members}
        unknown = [i for i in member if i not in ids]
        if unknown:
            raise SelectionError(f"{where} has no member {', '.join(str(i) for i in unknown)}; it holds {have}")
    out = [m for m in members if (variant is None or m["variant"] in variant)
           and (member is None or m["member"] in member)]
    if not out:
        raise SelectionError(f"{where}: no member is both of variant {', '.join(repr(v) for v in variant)} and "
                             f"member {', '.join(str(i) for i in member)}; it holds {have}")
    return out
