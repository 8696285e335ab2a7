"""Typed λ-calculus meanings for the CCG parser (section 2.6).

Terms are constants (entities, `yes`, `no`), variables, predicates applied to terms,
conjunctions, the definite description the(λx.φ), abstractions λx.φ and unreduced
applications f(x) of a variable. Combining two constituents is β-reduction,
(λx.φ) a → φ[x := a]. Substitution does not rename bound variables: every argument
substituted during parsing is the closed meaning of a finished constituent, which no
binder can capture.

Printed as in the thesis: `navigate(the(λx.office(x) ∧ possess(alice,x) ∧ person(alice)))`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

SPEAKER = "speaker"  # the constant "me", "my" and "I" mean, bound to the person talking at grounding


class Term:
    @cached_property
    def text(self) -> str:
        return self._format()

    def __str__(self) -> str:
        return self.text

    def _format(self) -> str:
        raise NotImplementedError


@dataclass(frozen=True, eq=True)
class Const(Term):
    name: str

    def _format(self) -> str:
        return self.name


@dataclass(frozen=True, eq=True)
class Var(Term):
    name: str

    def _format(self) -> str:
        return self.name


@dataclass(frozen=True, eq=True)
class Pred(Term):
    name: str
    args: tuple[Term, ...]

    def _format(self) -> str:
        return f"{self.name}({','.join(a.text for a in self.args)})"


@dataclass(frozen=True, eq=True)
class And(Term):
    parts: tuple[Term, ...]

    def _format(self) -> str:
        return " ∧ ".join(p.text for p in self.parts)


@dataclass(frozen=True, eq=True)
class Lam(Term):
    var: str
    body: Term

    def _format(self) -> str:
        return f"λ{self.var}.{self.body.text}"


@dataclass(frozen=True, eq=True)
class The(Term):
    description: Term  # a Lam

    def _format(self) -> str:
        return f"the({self.description.text})"


@dataclass(frozen=True, eq=True)
class App(Term):
    """A variable applied to a term, e.g. f(x) inside λf.the(λx.f(x) ∧ ...)."""

    func: Term
    arg: Term

    def _format(self) -> str:
        return f"{self.func.text}({self.arg.text})"


def apply(func: Term, arg: Term) -> Term:
    """β-reduce (func arg)."""
    if not isinstance(func, Lam):
        raise TypeError(f"cannot apply {func} to {arg}")
    return substitute(func.body, func.var, arg)


def substitute(term: Term, var: str, value: Term) -> Term:
    """term[var := value], β-reducing applications the substitution makes reducible and
    flattening nested conjunctions."""
    if isinstance(term, Var):
        return value if term.name == var else term
    if isinstance(term, Const):
        return term
    if isinstance(term, Pred):
        return Pred(term.name, tuple(substitute(a, var, value) for a in term.args))
    if isinstance(term, And):
        parts = []
        for part in (substitute(p, var, value) for p in term.parts):
            parts.extend(part.parts if isinstance(part, And) else [part])
        return And(tuple(parts))
    if isinstance(term, Lam):
        return term if term.var == var else Lam(term.var, substitute(term.body, var, value))
    if isinstance(term, The):
        return The(substitute(term.description, var, value))
    if isinstance(term, App):
        func, arg = substitute(term.func, var, value), substitute(term.arg, var, value)
        return apply(func, arg) if isinstance(func, Lam) else App(func, arg)
    raise TypeError(f"not a term: {term!r}")


def bind_constant(term: Term, name: str, value: Term) -> Term:
    """term with the constant `name` replaced by `value`: an indexical such as `speaker` ("me",
    "my") bound to whoever is talking when the meaning is grounded."""
    if isinstance(term, Const):
        return value if term.name == name else term
    if isinstance(term, Var):
        return term
    if isinstance(term, Pred):
        return Pred(term.name, tuple(bind_constant(a, name, value) for a in term.args))
    if isinstance(term, And):
        return And(tuple(bind_constant(p, name, value) for p in term.parts))
    if isinstance(term, Lam):
        return Lam(term.var, bind_constant(term.body, name, value))
    if isinstance(term, The):
        return The(bind_constant(term.description, name, value))
    if isinstance(term, App):
        return App(bind_constant(term.func, name, value), bind_constant(term.arg, name, value))
    raise TypeError(f"not a term: {term!r}")


def lam(variables: str, body: Term) -> Term:
    """lam("yx", φ) = λy.λx.φ"""
    for v in reversed(variables):
        body = Lam(v, body)
    return body


def pred(name: str, *args: str | Term) -> Pred:
    """pred("possess", "y", "x"): one-letter strings are variables, longer ones constants."""
    return Pred(name, tuple(a if isinstance(a, Term) else Var(a) if len(a) == 1 else Const(a) for a in args))


def read_term(text: str) -> Term:
    """The inverse of printing, for closed meanings (what crosses the bus between nlu and
    grounding): `bring(calendar,dave)`, `the(λx.office(x) ∧ possess(alice,x) ∧ person(alice))`."""
    position = 0
    bound: list[str] = []

    def expect(token: str) -> None:
        nonlocal position
        if not text.startswith(token, position):
            raise ValueError(f"expected {token!r} at {position} in {text!r}")
        position += len(token)

    def name() -> str:
        nonlocal position
        start = position
        while position < len(text) and (text[position].isalnum() or text[position] == "_"):
            position += 1
        if start == position:
            raise ValueError(f"expected a name at {start} in {text!r}")
        return text[start:position]

    def conjunction() -> Term:
        parts = [atom()]
        while text.startswith(" ∧ ", position):
            expect(" ∧ ")
            parts.append(atom())
        return parts[0] if len(parts) == 1 else And(tuple(parts))

    def atom() -> Term:
        nonlocal position
        if text.startswith("λ", position):
            expect("λ")
            var = name()
            expect(".")
            bound.append(var)
            body = conjunction()
            bound.pop()
            return Lam(var, body)
        head = name()
        if not text.startswith("(", position):
            return Var(head) if head in bound else Const(head)
        expect("(")
        args = [conjunction()]
        while text.startswith(",", position):
            expect(",")
            args.append(conjunction())
        expect(")")
        if head == "the" and len(args) == 1:
            return The(args[0])
        return App(Var(head), args[0]) if head in bound else Pred(head, tuple(args))

    term = conjunction()
    if position != len(text):
        raise ValueError(f"unexpected {text[position:]!r} in {text!r}")
    return term
