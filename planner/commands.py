"""Human commands of section IV: the Table II command dictionary, text → Ψ_H, Ψ_S (eq. 33-34).

A human command (HC) is a Subject Command (SC), a Task Command (TC), an optional duration and an
optional Priority Command (PC): "Agent 1 and 2 go to my position now", "One agent follow me
later", "All agents avoid collision with the human". :func:`parse_command` turns the text into a
:class:`ParsedCommand` (hand-written tokenizer and recursive-descent parser; every rejection is a
:class:`CommandError` with the offending position and a hint), and :func:`command_tasks` maps it
to STL tasks of the fragment of eq. 4 with windows *relative* to the command's execution time.
Shifting the windows to mission time according to the PC is the allocation step's job.

Grammar (case-insensitive; commas separate, a leading "please" and a trailing "." are ignored)::

    command  := subject task [duration] [priority] [duration]
    subject  := ("all" | "every") ("agents" | "agent")
              | ("agent" | "agents") ID (["and"] ID)*      "and" only when an ID follows it
              | (COUNT | "one" … "ten") ("agents" | "agent")
    task     := unit ("and" unit)*
    unit     := negation atom | atom ["until" atom ["is"] ["finished"]]
    negation := "do not" | "not" | "don't" | "dont"
    atom     := "go to" target | "stay" ("in" | "at") target
              | "avoid" ["collision[s] with"] target | "follow" human
              | "pick" ["up"] place | "bring" place ["to" human]
    target   := place | human | point | "agent" ID           ("agent" for avoid only)
    human    := "my position" | "me" | "the human" | "human"
    point    := "(" NUMBER NUMBER ")" | "point" NUMBER NUMBER
    duration := ("within" | "for") NUMBER [unit]            seconds unless "min"
    priority := "now" | "later" | "at" ["time"] ["t" ["="]] NUMBER [unit]

Place names are matched token by token, longest first, with an optional leading "the".
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from stlfleet.planner.stl import Predicate, Task

SubjectKind = Literal["all", "agents", "count"]
PriorityKind = Literal["now", "later", "at"]
TargetKind = Literal["place", "human", "point", "agent"]
Verb = Literal["go", "stay", "avoid", "follow", "pick", "bring"]

COMMAND_VERBS: tuple[str, ...] = (
    "go to",
    "stay in",
    "stay at",
    "avoid",
    "avoid collision with",
    "follow me",
    "pick",
    "pick up",
    "bring",
    "do not",
)
"""The phrases a task command starts with (Table II), in the order hints and completions use."""

NUMBER_WORDS: Mapping[str, int] = {
    "zero": 0,
    "one": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
}

_VERBS: Mapping[str, Verb] = {
    "go": "go",
    "stay": "stay",
    "avoid": "avoid",
    "follow": "follow",
    "pick": "pick",
    "bring": "bring",
}
_HUMAN_PHRASES: tuple[tuple[str, ...], ...] = (
    ("my", "position"),
    ("the", "human"),
    ("me",),
    ("human",),
)
_SECONDS = frozenset({"s", "sec", "secs", "second", "seconds"})
_MINUTES = frozenset({"min", "mins", "minute", "minutes"})
# words that end an unknown place name (for the extent shown in the error) or cannot start a task
_STOP_WORDS = frozenset({"and", "until", "within", "for", "now", "later", "at", "to"})
_NOT_A_TASK = _STOP_WORDS | {"do", "not", "don't", "dont", "finished", "is"}

_SUBJECT_HINT = (
    "start with who should act: 'all agents', 'agent 1', 'agents 1 and 2' or 'one agent'"
)
_TASK_HINT = "a task starts with one of: " + ", ".join(COMMAND_VERBS)
_TARGET_HINT = "a target is a place name, 'my position', a point like '(1.2, 3.4)' or 'agent 3'"
_DURATION_HINT = "a duration is a positive number of seconds, e.g. 'within 20 s' or 'for 20 s'"
_AT_HINT = "'at' takes the mission time of execution in seconds, e.g. 'at 80 s' or 'at t=80'"
_TAIL_HINT = (
    "a command ends with an optional duration ('within 20 s') and priority "
    "('now', 'later' or 'at 80 s')"
)
_FRAGMENT = "outside the STL fragment of eq. 4-5 (one G or F of μ or ¬μ per task)"


# --- errors ----------------------------------------------------------------------------------


class CommandError(Exception):
    """A command that cannot be accepted: what is wrong, where (0-based offset into the original
    text) and a hint on how to say it instead. ``str()`` renders the text with a caret."""

    def __init__(self, message: str, text: str = "", position: int = 0, hint: str = "") -> None:
        super().__init__(message)
        self.message = message
        self.text = text
        self.position = max(0, min(position, len(text)))
        self.hint = hint

    def __str__(self) -> str:
        # one display cell per character so the caret stays under ``position``
        shown = "".join(c if c.isprintable() and not c.isspace() else " " for c in self.text)
        lines = [self.message, f"  {shown}".rstrip(), "  " + " " * self.position + "^"]
        if self.hint:
            lines.append(f"hint: {self.hint}")
        return "\n".join(lines)


class _IncompleteError(Exception):
    """The text ended where the grammar needs more (partial mode only, for completions)."""


# --- structured commands ---------------------------------------------------------------------


@dataclass(frozen=True)
class Subject:
    """Subject Command: every agent, the listed agent ids, or any ``count`` agents (section IV)."""

    kind: SubjectKind
    agents: tuple[int, ...] = ()
    count: int = 0

    def describe(self) -> str:
        if self.kind == "all":
            return "all agents"
        if self.kind == "agents":
            ids = ", ".join(str(a) for a in self.agents)
            return f"agent{'s' if len(self.agents) > 1 else ''} {ids}"
        return f"{self.count} agent{'s' if self.count != 1 else ''}"


@dataclass(frozen=True)
class Priority:
    """Priority Command: ``now``, ``later`` or ``at`` an absolute mission ``time`` (s)."""

    kind: PriorityKind
    time: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("now", "later", "at"):
            raise ValueError(f"priority must be 'now', 'later' or 'at', not {self.kind!r}")
        if (self.kind == "at") != (self.time is not None):
            raise ValueError("a time is given exactly for the 'at' priority")
        if self.time is not None and not (math.isfinite(self.time) and self.time >= 0.0):
            raise ValueError(f"the execution time must be finite and ≥ 0, not {self.time!r}")

    def describe(self) -> str:
        return f"at t={self.time:g} s" if self.kind == "at" else self.kind


@dataclass(frozen=True)
class Target:
    """What a task refers to: a named ``place``, the tracked ``human``, a literal ``point`` (m)
    or another ``agent`` (avoid only). ``start``/``end`` locate it in the command's text."""

    kind: TargetKind
    name: str = ""
    point: tuple[float, float] | None = None
    agent: int | None = None
    start: int = field(default=0, compare=False)
    end: int = field(default=0, compare=False)

    @property
    def label(self) -> str:
        """The short name that labels the tasks made from this target."""
        if self.kind == "place":
            return self.name
        if self.kind == "human":
            return "human"
        if self.kind == "agent":
            return f"agent {self.agent}"
        x, y = self.point if self.point is not None else (math.nan, math.nan)
        return f"({x:g}, {y:g})"

    def describe(self) -> str:
        return "the human" if self.kind == "human" else self.label


@dataclass(frozen=True)
class Atom:
    """One Table II task command: ``verb`` applied to ``target`` (the human for follow)."""

    verb: Verb
    target: Target | None
    start: int = field(default=0, compare=False)

    def describe(self) -> str:
        target = self.target.describe() if self.target is not None else "?"
        if self.verb == "go":
            return f"go to {target}"
        if self.verb == "stay":
            return f"stay in {target}"
        if self.verb == "follow":
            return "follow me"
        return f"{self.verb} {target}"


@dataclass(frozen=True)
class NotTask:
    """ "Do not do task": ¬ψ, for go and stay only (¬F μ = G ¬μ, ¬G μ = F ¬μ)."""

    inner: Atom

    def describe(self) -> str:
        return f"do not {self.inner.describe()}"


@dataclass(frozen=True)
class UntilTask:
    """ "Do task 1 until task 2": ψ1 U ψ2, mapped by Remark 1 to G μ1 ∧ F μ2."""

    left: Atom
    right: Atom

    def describe(self) -> str:
        return f"{self.left.describe()} until {self.right.describe()}"


UnitTask = Atom | NotTask | UntilTask


@dataclass(frozen=True)
class AndTask:
    """ "Do task 1 and task 2": ψ1 ∧ ψ2 ∧ …"""

    items: tuple[UnitTask, ...]

    def describe(self) -> str:
        return " and ".join(item.describe() for item in self.items)


TaskExpr = Atom | NotTask | AndTask | UntilTask


def _atoms(expr: TaskExpr) -> tuple[Atom, ...]:
    if isinstance(expr, Atom):
        return (expr,)
    if isinstance(expr, NotTask):
        return (expr.inner,)
    if isinstance(expr, UntilTask):
        return (expr.left, expr.right)
    return tuple(a for item in expr.items for a in _atoms(item))


@dataclass(frozen=True)
class ParsedCommand:
    """A human command (HC = SC + TC + duration + PC) as structured data. ``duration`` is the
    window length in seconds, ``None`` for the default."""

    text: str
    subject: Subject
    task: TaskExpr
    priority: Priority
    duration: float | None = None

    def atoms(self) -> tuple[Atom, ...]:
        """Every atomic task command, in the order of the text."""
        return _atoms(self.task)

    def describe(self) -> str:
        """One line for humans, e.g. ``agents 1, 2: go to the human, now``."""
        within = f" within {self.duration:g} s" if self.duration is not None else ""
        return (
            f"{self.subject.describe()}: {self.task.describe()}{within}, {self.priority.describe()}"
        )


# --- tokenizer -------------------------------------------------------------------------------

_TOKEN_RE = re.compile(
    r"(?P<space>\s+)"
    r"|(?P<number>[+-]?(?:[0-9]+(?:\.[0-9]+)?|\.[0-9]+))"
    r"|(?P<word>[^\W\d_]\w*(?:['’][^\W\d_]+)?)"
    r"|(?P<punct>[(),=.])"
)


@dataclass(frozen=True)
class _Token:
    kind: Literal["word", "number", "punct"]
    text: str  # lower-cased, for matching
    start: int  # span in the original text
    end: int


def _lex(text: str) -> list[_Token]:
    """Tokens of ``text`` without whitespace and commas (they only separate)."""
    tokens: list[_Token] = []
    pos = 0
    while pos < len(text):
        m = _TOKEN_RE.match(text, pos)
        if m is None:
            raise CommandError(
                f"unexpected character {text[pos]!r}",
                text,
                pos,
                "a command is words, numbers, commas, parentheses and '='",
            )
        kind = m.lastgroup
        if kind in ("number", "word", "punct") and m.group() != ",":
            value = m.group().lower().replace("’", "'")
            tokens.append(_Token(kind, value, m.start(), m.end()))  # type: ignore[arg-type]
        pos = m.end()
    return tokens


def _phrase(name: str) -> tuple[str, ...]:
    """The token texts of a place name or phrase; empty if it cannot be typed."""
    try:
        return tuple(t.text for t in _lex(name))
    except CommandError:
        return ()


def _natural_key(name: str) -> tuple[tuple[int, str], ...]:
    """Sort key putting "shelf 2" before "shelf 10" (no int() of unbounded digit strings)."""
    parts = re.split(r"([0-9]+)", name.lower())
    return tuple(
        (len(p.lstrip("0")), p.lstrip("0")) if i % 2 else (0, p) for i, p in enumerate(parts)
    )


def _or_list(items: Sequence[str]) -> str:
    quoted = [f"'{s}'" for s in items]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]


def _closest(query: str, options: Sequence[str], normalized: Sequence[str]) -> list[str]:
    """The options closest to ``query`` by difflib ratio (ties kept, ratio ≥ 0.6)."""
    scores = [difflib.SequenceMatcher(None, query, n).ratio() for n in normalized]
    best = max(scores, default=0.0)
    if best < 0.6:
        return []
    return [o for o, s in zip(options, scores, strict=True) if s >= best - 1e-9]


def _known_places_hint(query: str, names: Sequence[str]) -> str:
    if not names:
        return "no places are known; use 'my position' or a point like '(1.2, 3.4)'"
    shown = ", ".join(names[:20]) + (f", … ({len(names) - 20} more)" if len(names) > 20 else "")
    close = _closest(query, names, [" ".join(_phrase(n)) for n in names])
    return (f"did you mean {_or_list(close)}? " if close else "") + f"known places: {shown}"


def _fleet_hint(agent_ids: Collection[int]) -> str:
    if not agent_ids:
        return "the fleet has no agents"
    return "the fleet's agents are " + ", ".join(str(a) for a in sorted(agent_ids))


# --- parser ----------------------------------------------------------------------------------

_Check = Callable[[Verb, int], None]  # (verb, its position) → raises if not allowed


class _Parser:
    """Recursive descent over the tokens of one command (grammar in the module docstring)."""

    def __init__(
        self,
        text: str,
        places: Collection[str],
        agent_ids: Collection[int],
        *,
        partial: bool = False,
    ) -> None:
        self.text = text
        self.partial = partial
        self.agent_ids = frozenset(int(a) for a in agent_ids)
        tokens = _lex(text)
        stripped = len(text.rstrip())
        self.eof = stripped + 1 if stripped < len(text) else stripped
        if tokens and tokens[-1].text == ".":
            self.eof = tokens.pop().start
        if tokens and tokens[0].text == "please":
            tokens.pop(0)
        self.tokens = tokens
        self.i = 0
        self.place_names = sorted({str(p) for p in places}, key=_natural_key)
        table: list[tuple[tuple[str, ...], TargetKind, str]] = []
        seen: set[tuple[str, ...]] = set()
        for name in self.place_names:
            toks = _phrase(name)
            variants = [toks] if not toks or toks[0] == "the" else [toks, ("the", *toks)]
            for v in variants:
                if v and v not in seen:
                    seen.add(v)
                    table.append((v, "place", name))
        for v in _HUMAN_PHRASES:
            if v not in seen:
                table.append((v, "human", "human"))
        # longest first; places win ties (stable sort keeps them before the human phrases)
        table.sort(key=lambda e: -len(e[0]))
        self.targets = table
        self.humans = [e for e in table if e[1] == "human"]

    # token helpers

    def peek(self, k: int = 0) -> _Token | None:
        j = self.i + k
        return self.tokens[j] if j < len(self.tokens) else None

    def at(self, *words: str, k: int = 0) -> bool:
        tok = self.peek(k)
        return tok is not None and tok.text in words

    def advance(self) -> _Token:
        tok = self.tokens[self.i]
        self.i += 1
        return tok

    def orig(self, tok: _Token) -> str:
        return self.text[tok.start : tok.end]

    def error(self, message: str, position: int, hint: str = "") -> CommandError:
        return CommandError(message, self.text, position, hint)

    def missing(self, what: str, hint: str) -> Exception:
        if self.partial:
            return _IncompleteError()
        return self.error(f"missing {what}", self.eof, hint)

    def expect(self, words: Sequence[str], after: str, hint: str) -> _Token:
        tok = self.peek()
        wanted = _or_list(words)
        if tok is None:
            raise self.missing(f"{wanted} after {after!r}", hint)
        if tok.text not in words:
            raise self.error(f"expected {wanted} after {after!r}", tok.start, hint)
        return self.advance()

    def match(
        self, table: Sequence[tuple[tuple[str, ...], TargetKind, str]], *, incomplete: bool = True
    ) -> tuple[int, TargetKind, str] | None:
        """The longest phrase of ``table`` at the cursor: (token count, kind, name)."""
        longest = max((len(e[0]) for e in table), default=0)
        ahead = tuple(t.text for t in self.tokens[self.i : self.i + longest])
        for toks, kind, name in table:
            if ahead[: len(toks)] == toks:
                return len(toks), kind, name
        at_end = self.i + len(ahead) == len(self.tokens)
        if (
            self.partial
            and incomplete
            and ahead
            and at_end
            and any(len(t) > len(ahead) and t[: len(ahead)] == ahead for t, _, _ in table)
        ):
            raise _IncompleteError()
        return None

    # grammar

    def parse(self) -> ParsedCommand:
        subject = self.subject()
        task = self.task()
        duration, priority = self.tail()
        return ParsedCommand(self.text, subject, task, priority or Priority("now"), duration)

    def subject(self) -> Subject:
        tok = self.peek()
        if tok is None:
            raise self.missing("subject", _SUBJECT_HINT)
        if tok.text in ("all", "every"):
            self.advance()
            self.expect(("agents", "agent"), self.orig(tok), _SUBJECT_HINT)
            return Subject("all")
        if tok.text in ("agent", "agents"):
            self.advance()
            ids = [self.agent_id(self.orig(tok))]
            while True:
                nxt = self.peek()
                if nxt is not None and nxt.kind == "number":
                    ids.append(self.agent_id(self.orig(self.tokens[self.i - 1])))
                elif self.at("and") and (after := self.peek(1)) is not None:
                    if after.kind != "number":
                        break
                    self.advance()
                    ids.append(self.agent_id("and"))
                elif self.at("and") and self.partial:
                    raise _IncompleteError()  # "agent 1 and" may go on with an id or a task
                else:
                    break
            return Subject("agents", agents=tuple(sorted(set(ids))))
        if tok.kind == "number" or tok.text in NUMBER_WORDS:
            self.advance()
            count = self.count(tok)
            self.expect(("agents", "agent"), self.orig(tok), "say e.g. 'two agents'")
            return Subject("count", count=count)
        if tok.text in _VERBS or tok.text in ("do", "not", "don't", "dont"):
            raise self.error("missing subject", tok.start, _SUBJECT_HINT)
        raise self.error(f"unknown subject {self.orig(tok)!r}", tok.start, _SUBJECT_HINT)

    def count(self, tok: _Token) -> int:
        fleet = len(self.agent_ids)
        if tok.kind == "word":
            n, shown = NUMBER_WORDS[tok.text], str(NUMBER_WORDS[tok.text])
        elif not tok.text.isdigit():
            raise self.error(
                f"an agent count is a whole number, not {self.orig(tok)!r}",
                tok.start,
                _SUBJECT_HINT,
            )
        else:
            small = len(tok.text) <= 18  # no int() of unbounded digit strings
            n = int(tok.text) if small else fleet + 1
            shown = str(n) if small else self.orig(tok)
        if n == 0:
            raise self.error(
                "the agent count must be at least 1", tok.start, "say 'one agent' or more"
            )
        if n > fleet:
            raise self.error(
                f"{shown} agents requested but the fleet has {fleet}",
                tok.start,
                f"ask for at most {fleet}, or 'all agents'; {_fleet_hint(self.agent_ids)}",
            )
        return n

    def agent_id(self, after: str) -> int:
        hint = _fleet_hint(self.agent_ids)
        tok = self.peek()
        if tok is None:
            raise self.missing(f"agent id after {after!r}", hint)
        if tok.kind != "number":
            raise self.error(f"expected an agent id after {after!r}", tok.start, hint)
        self.advance()
        if not tok.text.isdigit():
            raise self.error(
                f"agent ids are whole numbers, not {self.orig(tok)!r}", tok.start, hint
            )
        n = int(tok.text) if len(tok.text) <= 18 else -1
        if n not in self.agent_ids:
            raise self.error(f"unknown agent {self.orig(tok)}", tok.start, hint)
        return n

    def task(self) -> TaskExpr:
        items = [self.unit()]
        while self.at("and"):
            self.advance()
            items.append(self.unit())
        return items[0] if len(items) == 1 else AndTask(tuple(items))

    def unit(self) -> UnitTask:
        neg = self.peek()
        if neg is not None and neg.text in ("do", "not", "don't", "dont"):
            self.advance()
            if neg.text == "do":
                self.expect(("not",), "do", _TASK_HINT)
            start = neg.start

            def negatable(verb: Verb, _: int) -> None:
                if verb == "avoid":
                    raise self.error(
                        "cannot negate 'avoid'",
                        start,
                        f"'avoid' is a hard safety task (Ψ_H); negating a hard task is {_FRAGMENT}",
                    )
                if verb in ("follow", "pick", "bring"):
                    phrase = "follow me" if verb == "follow" else verb
                    raise self.error(
                        f"cannot negate {phrase!r}",
                        start,
                        f"{phrase!r} is a conjunction of tasks; its negation is a disjunction, "
                        f"{_FRAGMENT}",
                    )

            atom = self.atom(negatable)
            if self.at("until"):
                raise self.error(
                    "'until' cannot follow a negated task",
                    self.tokens[self.i].start,
                    "negate a single go or stay task, e.g. 'do not go to shelf 4'",
                )
            return NotTask(atom)
        left = self.atom()
        if not self.at("until"):
            return left
        self.advance()

        def until_side(verb: Verb, position: int) -> None:
            if verb not in ("go", "stay", "avoid"):
                phrase = "follow me" if verb == "follow" else verb
                raise self.error(
                    f"'until' joins go, stay and avoid tasks, not {phrase!r}",
                    position,
                    "A until B becomes G[0,D] μ_A ∧ F[D,D] μ_B (Remark 1): one predicate per side",
                )

        until_side(left.verb, left.start)
        right = self.atom(until_side)
        if self.at("is") and self.at("finished", k=1):
            self.i += 2
        elif self.at("finished"):
            self.advance()
        return UntilTask(left, right)

    def atom(self, check: _Check | None = None) -> Atom:
        tok = self.peek()
        if tok is None:
            raise self.missing("task", _TASK_HINT)
        verb = _VERBS.get(tok.text)
        if verb is None:
            raise self.no_task(tok)
        if check is not None:
            check(verb, tok.start)
        self.advance()
        said = self.orig(tok)
        if verb == "go":
            said = self.text[tok.start : self.expect(("to",), said, "e.g. 'go to shelf 4'").end]
        elif verb == "stay":
            word = self.expect(("in", "at"), said, "e.g. 'stay in shelf 4'")
            said = self.text[tok.start : word.end]
        elif verb == "avoid" and self.at("collision", "collisions"):
            self.advance()
            word = self.expect(("with",), "collision", "e.g. 'avoid collision with the human'")
            said = self.text[tok.start : word.end]
        elif verb == "pick" and self.at("up"):
            said = self.text[tok.start : self.advance().end]
        if verb == "follow":
            target = self.human_target(said, "only the human can be followed: 'follow me'")
        else:
            target = self.target(verb, said)
        if verb == "bring" and self.at("to"):
            hint = "bring delivers to the human, e.g. 'bring shelf 4 to me'"
            self.human_target(self.orig(self.advance()), hint)
        return Atom(verb, target, start=tok.start)

    def no_task(self, tok: _Token) -> CommandError:
        if tok.kind != "word" or tok.text in _NOT_A_TASK:
            return self.error("missing task", tok.start, _TASK_HINT)
        found = self.match(self.targets, incomplete=False)
        if found is not None:
            n, kind, name = found
            span = self.text[tok.start : self.tokens[self.i + n - 1].end]
            example = f"go to {name}" if kind == "place" else "follow me"
            return self.error(
                f"missing verb before {span!r}", tok.start, f"e.g. '{example}'; {_TASK_HINT}"
            )
        close = _closest(tok.text, list(_VERBS), list(_VERBS))
        guess = f"did you mean {_or_list(close)}? " if close else ""
        return self.error(f"unknown task {self.orig(tok)!r}", tok.start, guess + _TASK_HINT)

    def human_target(self, after: str, hint: str) -> Target:
        tok = self.peek()
        if tok is None:
            raise self.missing(f"'me' after {after!r}", hint)
        found = self.match(self.humans)
        if found is None:
            raise self.error(f"expected 'me' after {after!r}", tok.start, hint)
        self.i += found[0]
        return Target("human", name="human", start=tok.start, end=self.tokens[self.i - 1].end)

    def target(self, verb: Verb, after: str) -> Target:
        tok = self.peek()
        if tok is None:
            raise self.missing(f"target after {after!r}", _TARGET_HINT)
        found = self.match(self.targets)
        kind: TargetKind
        if found is not None:
            kind = found[1]
        elif tok.text in ("(", "point"):
            kind = "point"
        elif tok.text == "agent":
            kind = "agent"
        else:
            raise self.unknown_place(tok, after)
        if verb in ("pick", "bring") and kind != "place":
            raise self.error(
                f"{verb!r} needs a named place", tok.start, _known_places_hint("", self.place_names)
            )
        if kind == "agent" and verb != "avoid":
            raise self.error(
                f"{verb!r} cannot take an agent as its target",
                tok.start,
                "only 'avoid' takes another robot, e.g. 'avoid agent 3'",
            )
        if found is not None:
            self.i += found[0]
            end = self.tokens[self.i - 1].end
            return Target(kind, name=found[2], start=tok.start, end=end)
        self.advance()
        if kind == "agent":
            j = self.agent_id("agent")
            return Target("agent", agent=j, start=tok.start, end=self.tokens[self.i - 1].end)
        paren = tok.text == "("
        if not paren and self.at("("):
            self.advance()
            paren = True
        hint = "a point is '(x, y)' or 'point x y' in metres"
        x = self.number("an x coordinate", self.orig(tok), hint)
        y = self.number("a y coordinate", self.orig(self.tokens[self.i - 1]), hint)
        if paren:
            self.expect((")",), self.orig(self.tokens[self.i - 1]), hint)
        return Target("point", point=(x, y), start=tok.start, end=self.tokens[self.i - 1].end)

    def unknown_place(self, tok: _Token, after: str) -> CommandError:
        j = self.i
        while (
            j < len(self.tokens)
            and self.tokens[j].kind in ("word", "number")
            and self.tokens[j].text not in _STOP_WORDS
        ):
            j += 1
        if j == self.i:
            return self.error(f"expected a target after {after!r}", tok.start, _TARGET_HINT)
        span = self.text[tok.start : self.tokens[j - 1].end]
        query = " ".join(t.text for t in self.tokens[self.i : j])
        return self.error(
            f"unknown place {span!r}", tok.start, _known_places_hint(query, self.place_names)
        )

    def number(self, what: str, after: str, hint: str) -> float:
        tok = self.peek()
        if tok is None:
            raise self.missing(f"{what} after {after!r}", hint)
        if tok.kind != "number":
            raise self.error(f"expected {what} after {after!r}", tok.start, hint)
        self.advance()
        value = float(tok.text)
        if not math.isfinite(value):
            raise self.error(f"{self.orig(tok)!r} is too large", tok.start, hint)
        return value

    def unit_scale(self) -> float:
        if self.at(*_SECONDS):
            self.advance()
            return 1.0
        if self.at(*_MINUTES):
            self.advance()
            return 60.0
        return 1.0

    def tail(self) -> tuple[float | None, Priority | None]:
        duration: float | None = None
        priority: Priority | None = None
        first = True
        while (tok := self.peek()) is not None:
            if duration is None and tok.text in ("within", "for"):
                duration = self.duration()
            elif priority is None and tok.text in ("now", "later", "at"):
                priority = self.priority()
            else:
                if tok.text in ("now", "later", "at"):
                    hint = "the priority is given once"
                elif tok.text in ("within", "for"):
                    hint = "the duration is given once"
                else:
                    hint = ("join tasks with 'and' or 'until'; " if first else "") + _TAIL_HINT
                raise self.error(f"unexpected {self.orig(tok)!r}", tok.start, hint)
            first = False
        return duration, priority

    def duration(self) -> float:
        word = self.advance()
        value = self.number("a duration", self.orig(word), _DURATION_HINT)
        num = self.tokens[self.i - 1]
        seconds = value * self.unit_scale()
        if not seconds > 0.0:
            raise self.error("the duration must be positive", num.start, _DURATION_HINT)
        if not math.isfinite(seconds):
            raise self.error("the duration is too long", num.start, _DURATION_HINT)
        return seconds

    def priority(self) -> Priority:
        word = self.advance()
        if word.text != "at":
            return Priority(word.text)  # type: ignore[arg-type]
        if self.at("time"):
            self.advance()
        if self.at("t"):
            self.advance()
            if self.at("="):
                self.advance()
        after = self.orig(self.tokens[self.i - 1])
        value = self.number("a time", after, _AT_HINT)
        num = self.tokens[self.i - 1]
        t = value * self.unit_scale() + 0.0  # + 0.0 turns -0.0 into 0.0
        if t < 0.0:
            raise self.error("the execution time must be ≥ 0 s", num.start, _AT_HINT)
        if not math.isfinite(t):
            raise self.error("the execution time is too large", num.start, _AT_HINT)
        return Priority("at", time=t)


def parse_command(
    text: str, *, places: Collection[str], agent_ids: Collection[int]
) -> ParsedCommand:
    """Parse a human command (section IV) into a :class:`ParsedCommand`.

    ``places`` are the names a target may use (matched case-insensitively, longest first);
    ``agent_ids`` the fleet's agents. Raises :class:`CommandError` — and nothing else — for any
    text it cannot accept.
    """
    return _Parser(text, places, agent_ids).parse()


# --- completions -----------------------------------------------------------------------------


def _viable(text: str, places: Collection[str], agent_ids: Collection[int]) -> bool:
    """Whether ``text`` is a command or the beginning of one."""
    try:
        _Parser(text, places, agent_ids, partial=True).parse()
    except _IncompleteError:
        return True
    except CommandError:
        return False
    return True


def completions(prefix_text: str, places: Collection[str], agent_ids: Collection[int]) -> list[str]:
    """Proposals for the word being typed at the end of ``prefix_text`` (tab completion).

    Each proposal replaces the trailing partial word (empty after a space) and keeps the text a
    valid command or the start of one: subject words, task verbs, place names (or the rest of a
    multi-word name already begun), human words, agent ids, connectives, durations and priorities.
    """
    partial = re.search(r"[\w'’]*\Z", prefix_text)
    assert partial is not None  # the pattern matches the empty string
    before = prefix_text[: partial.start()]
    typed = partial.group().lower().replace("’", "'")
    try:
        done = [t.text for t in _lex(before)]
    except CommandError:
        return []
    ids = sorted({int(a) for a in agent_ids})
    words = list(NUMBER_WORDS)[1 : min(len(ids), 10) + 1]
    vocabulary = [
        "all agents",
        "every agent",
        "agent",
        "agents",
        *(f"{w} agent{'s' if n else ''}" for n, w in enumerate(words)),
        *COMMAND_VERBS,
        *sorted({str(p) for p in places}, key=_natural_key),
        "my position",
        "me",
        "the human",
        "point",
        "and",
        "until",
        "within",
        "for",
        "s",
        "seconds",
        "now",
        "later",
        "at",
    ]
    if done and done[-1] in ("agent", "agents", "and"):
        vocabulary += [str(a) for a in ids]
    glue = "" if not before or before[-1].isspace() or before[-1] in "(," else " "
    out: list[str] = []
    for phrase in vocabulary:
        toks = _phrase(phrase)
        for k in range(len(toks)):
            if k and (len(done) < k or tuple(done[-k:]) != toks[:k]):
                continue
            proposal = phrase if k == 0 else " ".join(toks[k:])
            if proposal in out or not proposal.lower().startswith(typed):
                continue
            if _viable(before + glue + proposal, places, agent_ids):
                out.append(proposal)
    return out


# --- mapping to STL tasks (Table II, eq. 33-34) ----------------------------------------------


@dataclass(frozen=True)
class CommandDefaults:
    """Parameters of the Table II formulas (SI units)."""

    window: float = 15.0
    """Window length D (s) when the command gives no duration."""
    human_radius: float = 0.6
    """d_r (m): radius of the goal disc around the human for "go to my position" / follow."""
    human_safe: float = 0.35
    """d_safe (m) kept from the human (avoid, follow); at most ``human_radius`` (Table II)."""
    agent_safe: float = 0.4
    """d_safe (m) kept from another agent for "avoid agent j"."""
    place_safe: float = 0.3
    """Clearance (m) from a place's centre for "avoid <place>"."""
    point_radius: float = 0.2
    """Radius (m) of the disc around a literal point (reach and avoid)."""
    dwell: float = 3.0
    """Time (s) to stay at a place when picking."""

    def __post_init__(self) -> None:
        positive = (
            "window",
            "human_radius",
            "human_safe",
            "agent_safe",
            "place_safe",
            "point_radius",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, not {value!r}")
        if not (math.isfinite(self.dwell) and self.dwell >= 0.0):
            raise ValueError(f"dwell must be finite and ≥ 0, not {self.dwell!r}")
        if self.human_safe > self.human_radius:
            raise ValueError("Table II needs human_safe ≤ human_radius (d_safe ≤ d_r)")


DEFAULTS = CommandDefaults()


@dataclass(frozen=True)
class HumanTasks:
    """Ψ_H (``hard``, eq. 33) and Ψ_S (``soft``, eq. 34) of one command, with windows relative
    to its execution time (0 ≤ a^h ≤ b^h ≤ ``duration``, seconds)."""

    hard: tuple[Task, ...]
    soft: tuple[Task, ...]
    duration: float

    @property
    def tasks(self) -> tuple[Task, ...]:
        return self.hard + self.soft


class _Mapper:
    def __init__(
        self,
        cmd: ParsedCommand,
        places: Mapping[str, tuple[tuple[float, float], float]],
        human_position: tuple[float, float] | None,
        defaults: CommandDefaults,
    ) -> None:
        self.cmd = cmd
        self.places = places
        self.human_position = human_position
        self.d = defaults
        self.D = cmd.duration if cmd.duration is not None else defaults.window

    def error(self, message: str, position: int, hint: str = "") -> CommandError:
        return CommandError(message, self.cmd.text, position, hint)

    def task(
        self,
        op: Literal["F", "G"],
        pred: Predicate,
        a: float,
        b: float,
        label: str,
        *,
        hard: bool = False,
    ) -> Task:
        return Task(op, pred, a, b, hard=hard, origin=self.cmd.text, label=label)

    def human(self, position: int, word: str) -> tuple[float, float]:
        if self.human_position is None:
            raise self.error(
                f"no tracked human for {word!r}",
                position,
                "the human's position is not known yet (no motion-capture pose); "
                "wait for tracking, or use a place or a point like '(1.2, 3.4)'",
            )
        x, y = self.human_position
        return (float(x), float(y))

    def human_of(self, target: Target) -> tuple[float, float]:
        return self.human(target.start, self.cmd.text[target.start : target.end] or "human")

    def place(self, target: Target) -> tuple[tuple[float, float], float]:
        entry = self.places.get(target.name)
        if entry is None:
            wanted = _phrase(target.name)
            entry = next((v for k, v in self.places.items() if _phrase(k) == wanted), None)
        if entry is None:
            names = sorted(self.places, key=_natural_key)
            raise self.error(
                f"unknown place {target.name!r}",
                target.start,
                _known_places_hint(target.name.lower(), names),
            )
        center, radius = entry
        return (float(center[0]), float(center[1])), float(radius)

    def target_of(self, atom: Atom) -> Target:
        if atom.target is None:
            raise self.error(f"{atom.verb!r} needs a target", atom.start, _TARGET_HINT)
        return atom.target

    def reach(self, target: Target) -> Predicate:
        if target.kind == "place":
            center, radius = self.place(target)
            return Predicate("reach", center, radius)
        if target.kind == "human":
            return Predicate("reach", self.human_of(target), self.d.human_radius)
        if target.kind == "point" and target.point is not None:
            return Predicate("reach", target.point, self.d.point_radius)
        raise self.error(
            f"cannot reach {target.label!r}", target.start, "only 'avoid' takes another agent"
        )

    def avoid(self, target: Target) -> Predicate:
        if target.kind == "place":
            return Predicate("avoid", self.place(target)[0], self.d.place_safe)
        if target.kind == "human":
            return Predicate("avoid", self.human_of(target), self.d.human_safe, body="human")
        if target.kind == "agent":
            return Predicate("avoid", (0.0, 0.0), self.d.agent_safe, body=f"agent{target.agent}")
        if target.point is None:
            raise self.error("a point target needs coordinates", target.start, _TARGET_HINT)
        return Predicate("avoid", target.point, self.d.point_radius)

    def predicate(self, atom: Atom) -> Predicate:
        target = self.target_of(atom)
        return self.avoid(target) if atom.verb == "avoid" else self.reach(target)

    def follow(self, hp: tuple[float, float], a: float, b: float) -> list[Task]:
        # Table II ψ_follow: the centre is p_h(t_c), fixed at the command time (no tracking)
        return [
            self.task("F", Predicate("reach", hp, self.d.human_radius), a, b, "human"),
            self.task("G", Predicate("avoid", hp, self.d.human_safe), a, b, "human"),
        ]

    def pick(self, atom: Atom, a: float, b: float) -> list[Task]:
        dwell = self.d.dwell
        if b - a <= dwell:
            need = dwell if atom.verb == "pick" else 2.0 * dwell
            what = "the" if atom.verb == "pick" else "twice the"
            suggest = max(self.d.window, math.floor(need) + 1.0)
            raise self.error(
                f"{atom.verb!r} needs a window longer than {what} {dwell:g} s dwell",
                atom.start,
                f"the window is {self.D:g} s; give a longer duration, e.g. 'within {suggest:g} s'",
            )
        target = self.target_of(atom)
        pred = self.reach(target)
        return [
            self.task("F", pred, a, b - dwell, target.label),
            self.task("G", pred, b - dwell, b, target.label),
        ]

    def atom(self, atom: Atom) -> list[Task]:
        D = self.D
        if atom.verb == "follow":
            return self.follow(self.human_of(self.target_of(atom)), 0.0, D)
        if atom.verb == "pick":
            return self.pick(atom, 0.0, D)
        if atom.verb == "bring":
            tasks = self.pick(atom, 0.0, D / 2.0)
            word = self.cmd.text[atom.start : atom.start + len("bring")]
            return tasks + self.follow(self.human(atom.start, word), D / 2.0, D)
        label = self.target_of(atom).label
        pred = self.predicate(atom)
        if atom.verb == "go":
            return [self.task("F", pred, 0.0, D, label)]
        if atom.verb == "stay":
            return [self.task("G", pred, 0.0, D, label)]
        return [self.task("G", pred, 0.0, D, label, hard=True)]

    def expr(self, expr: TaskExpr) -> list[Task]:
        D = self.D
        if isinstance(expr, Atom):
            return self.atom(expr)
        if isinstance(expr, AndTask):
            return [t for item in expr.items for t in self.expr(item)]
        if isinstance(expr, NotTask):
            inner = expr.inner
            if inner.verb not in ("go", "stay"):
                raise self.error(f"cannot negate {inner.verb!r}", inner.start, _FRAGMENT)
            # ¬F μ = G ¬μ and ¬G μ = F ¬μ
            op: Literal["F", "G"] = "G" if inner.verb == "go" else "F"
            neg = self.reach(self.target_of(inner)).negated()
            return [self.task(op, neg, 0.0, D, self.target_of(inner).label)]
        left, right = expr.left, expr.right
        for side in (left, right):
            if side.verb not in ("go", "stay", "avoid"):
                raise self.error(
                    f"'until' joins go, stay and avoid tasks, not {side.verb!r}", side.start
                )
        # Remark 1: ψ1 U_[0,D] ψ2 ⇐ G_[0,D] μ1 ∧ F_[D,D] μ2
        return [
            self.task("G", self.predicate(left), 0.0, D, self.target_of(left).label),
            self.task("F", self.predicate(right), D, D, self.target_of(right).label),
        ]


def command_tasks(
    cmd: ParsedCommand,
    *,
    places: Mapping[str, tuple[tuple[float, float], float]],
    human_position: tuple[float, float] | None,
    defaults: CommandDefaults = DEFAULTS,
) -> HumanTasks:
    """Ψ_H, Ψ_S (eq. 33-34) of a parsed command through the Table II dictionary.

    ``places`` maps a place name to (centre (m), radius (m)); ``human_position`` is the tracked
    human at the command time (m), ``None`` if untracked. Windows are relative to the command's
    execution time, [0, D] with D the command's duration or ``defaults.window``. Avoidance tasks
    are hard (Ψ_H), all others soft (Ψ_S); tasks keep the order of the text, duplicates dropped.
    Raises :class:`CommandError` for a human target without a tracked human, a place missing from
    ``places``, or a pick/bring window too short for the dwell.
    """
    mapper = _Mapper(cmd, places, human_position, defaults)
    tasks = list(dict.fromkeys(mapper.expr(cmd.task)))
    return HumanTasks(
        hard=tuple(t for t in tasks if t.hard),
        soft=tuple(t for t in tasks if not t.hard),
        duration=mapper.D,
    )
