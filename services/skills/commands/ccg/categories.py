"""CCG syntactic categories and the combinators the parser uses (section 2.6).

A category is atomic (S, NP, N, PP) or a function X/Y (takes a Y on its right) or X\\Y
(takes a Y on its left). Forward application X/Y : f  Y : a  ⇒  X : f(a); backward
application Y : a  X\\Y : f  ⇒  X : f(a). Written in the usual notation, left-associative:
`(S/NP)/NP` is also `S/NP/NP`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cache, cached_property


@dataclass(frozen=True, eq=False)
class Category:
    result: Category | None = None
    slash: str = ""
    argument: Category | None = None
    atom: str = ""

    def __eq__(self, other) -> bool:  # the parser's hot path: identity first, then the cached text
        return self is other or (isinstance(other, Category) and self.text == other.text)

    def __hash__(self) -> int:  # categories key every chart cell: hash the cached text, not the tree
        return self._hash

    @cached_property
    def _hash(self) -> int:
        return hash(self.text)

    @property
    def is_function(self) -> bool:
        return bool(self.slash)

    def __str__(self) -> str:
        return self.text

    @cached_property
    def text(self) -> str:
        if not self.is_function:
            return self.atom
        left = f"({self.result})" if self.result.is_function else str(self.result)
        right = f"({self.argument})" if self.argument.is_function else str(self.argument)
        return f"{left}{self.slash}{right}"


@cache
def category(text: str) -> Category:
    """Parse `(S/NP)/NP`, `NP\\NP`, `S`."""
    tokens = [c for c in text.replace(" ", "")]
    position = 0

    def primary() -> Category:
        nonlocal position
        if tokens[position] == "(":
            position += 1
            inner = expression()
            if position >= len(tokens) or tokens[position] != ")":
                raise ValueError(f"unbalanced category {text!r}")
            position += 1
            return inner
        start = position
        while position < len(tokens) and tokens[position].isalpha():
            position += 1
        if start == position:
            raise ValueError(f"bad category {text!r}")
        return Category(atom="".join(tokens[start:position]))

    def expression() -> Category:
        nonlocal position
        result = primary()
        while position < len(tokens) and tokens[position] in "/\\":
            slash = tokens[position]
            position += 1
            result = Category(result, slash, primary())
        return result

    parsed = expression()
    if position != len(tokens):
        raise ValueError(f"bad category {text!r}")
    return parsed


@cache
def combine(left: Category, right: Category) -> tuple[Category, str] | None:
    """The result category and which side is the function ("left" / "right"), or None."""
    if left.slash == "/" and left.argument == right:
        return left.result, "left"
    if right.slash == "\\" and right.argument == left:
        return right.result, "right"
    return None
