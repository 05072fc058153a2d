"""Key expressions matched exactly as zenoh matches them, with typed errors.

Requires: eclipse-zenoh (its ``KeyExpr`` does the matching, so ``*``, ``**``, ``$*`` and verbatim
``@`` chunks behave as on the wire). Provides ``key_expr`` (validate, KeyExprError instead of
zenoh's ``ZError``), ``is_wildcard``, ``intersects`` / ``includes`` and ``KeyExprCache`` (parsed
expressions by string, bounded, for matchers that see the same keys again and again).
"""

from __future__ import annotations

import zenoh

from fabcore.errors import KeyExprError

_WILDCARD_CHARS = "*$"


def key_expr(expr: str) -> zenoh.KeyExpr:
    """The parsed key expression; KeyExprError (naming it and zenoh's reason) if it is not canonical."""
    try:
        return zenoh.KeyExpr(str(expr))
    except zenoh.ZError as err:
        raise KeyExprError(f"invalid key expression {expr!r}: {_first_line(err)}") from None


def is_wildcard(expr: str) -> bool:
    """True if ``expr`` may match more than one key (it has a ``*`` or ``$*`` chunk)."""
    return "*" in expr or "$" in expr  # _WILDCARD_CHARS, spelled out: this runs for every sample


def intersects(a: str, b: str) -> bool:
    """True if some key matches both expressions (zenoh's rule for who receives a put or a query)."""
    if not is_wildcard(a) and not is_wildcard(b):
        key_expr(a), key_expr(b)
        return a == b
    return key_expr(a).intersects(key_expr(b))


def includes(a: str, b: str) -> bool:
    """True if every key matching ``b`` matches ``a``."""
    if not is_wildcard(a) and not is_wildcard(b):
        key_expr(a), key_expr(b)
        return a == b
    return key_expr(a).includes(key_expr(b))


def _first_line(err: BaseException) -> str:
    """zenoh's message without the ' at <source file>' suffix it appends."""
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    return text.split(" at /", 1)[0]


class KeyExprCache:
    """Parsed key expressions by string; at most ``max_entries`` (the oldest are forgotten first)."""

    def __init__(self, max_entries: int = 4096) -> None:
        self.max_entries = max_entries
        self._parsed: dict[str, zenoh.KeyExpr] = {}
        self._pairs: dict[tuple[str, str], bool] = {}  # intersects() answers (a few subscriptions, many keys)

    def get(self, expr: str) -> zenoh.KeyExpr:
        ke = self._parsed.get(expr)
        if ke is None:
            ke = key_expr(expr)
            if len(self._parsed) >= self.max_entries:
                del self._parsed[next(iter(self._parsed))]
            self._parsed[expr] = ke
        return ke

    def intersects(self, a: str, b: str) -> bool:
        if not is_wildcard(a) and not is_wildcard(b):
            return a == b
        pair = (a, b)
        hit = self._pairs.get(pair)
        if hit is None:
            hit = self.get(a).intersects(self.get(b))
            if len(self._pairs) >= 4 * self.max_entries:
                self._pairs.clear()
            self._pairs[pair] = hit
        return hit


__all__ = ["KeyExprCache", "includes", "intersects", "is_wildcard", "key_expr"]
