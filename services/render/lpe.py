"""Light-path expressions compiled into one deterministic automaton per job.

A component is a family of light paths written in Heckbert's notation: `E` the eye,
then one letter per scattering vertex (`D` diffuse, `R` specular/glossy reflection,
`T` specular/glossy transmission), then `L` the light. The syntax is a regular
expression over those letters: `.` (any one of D, R, T — never L), `*`, `+`, `?`,
alternation `|`, grouping `( )` and sets `[DR]` / `[^T]`. An expression starts with
`E`; where it does not end with `L` one is appended (`ED` means `EDL`).

Compilation follows Thompson then Rabin–Scott: every expression becomes a Thompson
NFA over the scattering symbols between E and L; the subset construction runs all of
them at once, so a DFA state remembers, per component, the NFA states still alive.
Components are disjoint by order — a complete path belongs to the first component
that accepts it — and `residual` (always last) takes the paths none accepts, so the
components partition path space and sum to the full image. Moore's refinement then
merges equivalent states; the integrator carries one state index per lane, so fewer
states means a smaller table gathered per bounce. The state from which no user
component can match any more is the dead state; its emissions go to residual.

This module knows nothing about rendering (as Open Shading Language keeps its LPE
automata apart from its renderer): the integrator reads `transition` and `emit`.
"""
from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

SYMBOLS = ("D", "R", "T")  # scattering symbols; the index is the symbol id
SYMBOL_ID = {symbol: index for index, symbol in enumerate(SYMBOLS)}
EYE = "E"
LIGHT = "L"
RESIDUAL = "residual"

DEFAULT_COMPONENTS: list[tuple[str, str]] = [
    ("diffuse_direct", "EDL"),
    ("diffuse_indirect", "ED.+L"),
    ("reflection", "ER+D.*L"),
    ("transmission", "ET+D.*L"),
    ("emission", "EL"),
]

# Component names become EXR layer names (`<name>.R`, `<name>.var.R`), so they must
# not contain dots and must not collide with the frame file's other layers.
RESERVED_NAMES = frozenset({RESIDUAL, "color", "albedo", "normal", "position", "depth", "visibility"})
# Layer names whose channels the frame files fix (XY: store/exr.py's channel_letters),
# so a component of three (RGB) could not be written under them.
_CHANNEL_NAMES = frozenset({"motion", "motion_prev", "flow_fwd", "flow_bwd"})
# The renderer's own layers (integrator.PRIMARY_ALBEDO, PRIMARY_EMISSION): a component
# of the same name would give the film, or the frame file, two layers of one name.
RENDERER_AOV_NAMES = frozenset({"primary_albedo", "primary_emission"})
_NAME_PATTERN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class LPEError(ValueError):
    """A malformed light-path expression or component list."""


# --------------------------------------------------------------------------------------
# Parsing: expression text -> syntax tree
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Symbols:
    """One vertex drawn from a set of symbols (a literal, `.`, or `[...]`)."""
    symbols: frozenset[str]


@dataclass(frozen=True)
class _Light:
    position: int


@dataclass(frozen=True)
class _Eye:
    position: int


@dataclass(frozen=True)
class _Concat:
    items: tuple


@dataclass(frozen=True)
class _Alternation:
    options: tuple
    position: int


@dataclass(frozen=True)
class _Repeat:
    item: object
    low: int          # 0 for * and ?, 1 for +
    unbounded: bool   # True for * and +


class _Parser:
    """Recursive descent over: alt := concat ('|' concat)*; concat := repeat+;
    repeat := atom [*+?]*; atom := letter | '.' | '[' set ']' | '(' alt ')'."""

    def __init__(self, expression: str):
        self.expression = expression
        self.tokens = [(char, pos) for pos, char in enumerate(expression) if not char.isspace()]
        self.index = 0

    def error(self, message: str, position: int | None = None) -> LPEError:
        if position is None:
            position = self.tokens[self.index][1] if self.index < len(self.tokens) else len(self.expression)
        return LPEError(f"light-path expression {self.expression!r}, position {position}: {message}")

    def peek(self) -> str | None:
        return self.tokens[self.index][0] if self.index < len(self.tokens) else None

    def take(self) -> tuple[str, int]:
        token = self.tokens[self.index]
        self.index += 1
        return token

    def parse(self):
        if not self.tokens:
            raise self.error("empty expression; a path starts with E, e.g. 'EDL'", 0)
        tree = self.alternation()
        if self.peek() is not None:
            char, pos = self.take()
            raise self.error(f"unexpected {char!r}" + (" (no group open)" if char == ")" else ""), pos)
        return tree

    def alternation(self):
        start = self.tokens[self.index][1] if self.index < len(self.tokens) else len(self.expression)
        options = [self.concatenation()]
        while self.peek() == "|":
            self.take()
            options.append(self.concatenation())
        return options[0] if len(options) == 1 else _Alternation(tuple(options), start)

    def concatenation(self):
        items = []
        while self.peek() is not None and self.peek() not in "|)":
            items.append(self.repetition())
        if not items:
            raise self.error("empty alternative or group; use '?' for an optional part")
        return items[0] if len(items) == 1 else _Concat(tuple(items))

    def repetition(self):
        item = self.atom()
        while self.peek() is not None and self.peek() in "*+?":
            char, pos = self.take()
            if isinstance(item, (_Eye, _Light)):
                raise self.error(f"{'E' if isinstance(item, _Eye) else 'L'} cannot be repeated", pos)
            item = _Repeat(item, low=1 if char == "+" else 0, unbounded=char != "?")
        return item

    def atom(self):
        char, pos = self.take()
        if char in SYMBOL_ID:
            return _Symbols(frozenset(char))
        if char == ".":
            return _Symbols(frozenset(SYMBOLS))
        if char == EYE:
            return _Eye(pos)
        if char == LIGHT:
            return _Light(pos)
        if char == "[":
            return self.symbol_set(pos)
        if char == "(":
            inner = self.alternation()
            if self.peek() != ")":
                raise self.error(f"group opened at position {pos} is not closed")
            self.take()
            return inner
        if char in "*+?":
            raise self.error(f"{char!r} has nothing to repeat", pos)
        raise self.error(f"unknown symbol {char!r}; expected one of E D R T L . * + ? | ( ) [ ]", pos)

    def symbol_set(self, open_position: int) -> _Symbols:
        negate = self.peek() == "^"
        if negate:
            self.take()
        members: set[str] = set()
        while self.peek() != "]":
            if self.peek() is None:
                raise self.error(f"set opened at position {open_position} is not closed")
            char, pos = self.take()
            if char not in SYMBOL_ID:
                raise self.error(f"a set holds only scattering symbols D R T, not {char!r}", pos)
            members.add(char)
        self.take()
        chosen = set(SYMBOLS) - members if negate else members
        if not chosen:
            raise self.error("set matches no symbol", open_position)
        return _Symbols(frozenset(chosen))


def _contains(tree, kind) -> int | None:
    """Position of the first node of `kind` inside tree, or None."""
    if isinstance(tree, kind):
        return tree.position
    if isinstance(tree, _Concat):
        children = tree.items
    elif isinstance(tree, _Alternation):
        children = tree.options
    elif isinstance(tree, _Repeat):
        children = (tree.item,)
    else:
        return None
    for child in children:
        found = _contains(child, kind)
        if found is not None:
            return found
    return None


def parse_expression(expression: str):
    """Parse `expression`; return (normalised text, syntax tree of the part between E and L).

    The tree covers only the scattering vertices: E must be the first item of the
    top-level concatenation and L, if written, its last.
    """
    if not isinstance(expression, str):
        raise LPEError(f"light-path expression must be a string, not {type(expression).__name__}")
    parser = _Parser(expression)
    tree = parser.parse()
    if isinstance(tree, _Alternation):
        raise parser.error("every path starts at E: put alternatives inside a group after E, e.g. 'E(D|R)L'",
                           tree.position)
    items = list(tree.items) if isinstance(tree, _Concat) else [tree]
    if not isinstance(items[0], _Eye):
        raise parser.error("an expression must start with E (the eye)", parser.tokens[0][1])
    items.pop(0)
    written_light = bool(items) and isinstance(items[-1], _Light)
    if written_light:
        items.pop()
    for item in items:
        eye = _contains(item, _Eye)
        if eye is not None:
            raise parser.error("E (the eye) may appear only once, at the start", eye)
        light = _contains(item, _Light)
        if light is not None:
            raise parser.error("L (the light) may appear only once, at the end", light)
    compact = "".join(char for char, _ in parser.tokens)
    normalised = compact if written_light else compact + LIGHT
    return normalised, _Concat(tuple(items))


# --------------------------------------------------------------------------------------
# Thompson's construction: syntax tree -> NFA over the scattering symbols
# --------------------------------------------------------------------------------------

@dataclass
class _NFA:
    """States are ints; `moves[s]` maps a symbol to target states, `epsilon[s]` lists
    epsilon targets. One start state, one accepting state (Thompson's invariant)."""
    moves: list[dict[str, set[int]]] = field(default_factory=list)
    epsilon: list[list[int]] = field(default_factory=list)
    start: int = 0
    accept: int = 0

    def new_state(self) -> int:
        self.moves.append({})
        self.epsilon.append([])
        return len(self.moves) - 1

    def fragment(self, tree) -> tuple[int, int]:
        """Build tree's fragment; return its (entry, exit) states."""
        if isinstance(tree, _Symbols):
            entry, exit_ = self.new_state(), self.new_state()
            for symbol in tree.symbols:
                self.moves[entry].setdefault(symbol, set()).add(exit_)
            return entry, exit_
        if isinstance(tree, _Concat):
            entry = exit_ = self.new_state()
            for item in tree.items:
                item_entry, item_exit = self.fragment(item)
                self.epsilon[exit_].append(item_entry)
                exit_ = item_exit
            return entry, exit_
        if isinstance(tree, _Alternation):
            entry, exit_ = self.new_state(), self.new_state()
            for option in tree.options:
                option_entry, option_exit = self.fragment(option)
                self.epsilon[entry].append(option_entry)
                self.epsilon[option_exit].append(exit_)
            return entry, exit_
        if isinstance(tree, _Repeat):
            entry, exit_ = self.new_state(), self.new_state()
            item_entry, item_exit = self.fragment(tree.item)
            self.epsilon[entry].append(item_entry)
            self.epsilon[item_exit].append(exit_)
            if tree.low == 0:
                self.epsilon[entry].append(exit_)
            if tree.unbounded:
                self.epsilon[item_exit].append(item_entry)
            return entry, exit_
        raise TypeError(f"unexpected syntax node {tree!r}")

    @classmethod
    def from_tree(cls, tree) -> "_NFA":
        nfa = cls()
        nfa.start, nfa.accept = nfa.fragment(tree)
        return nfa

    def closure(self, states: Iterable[int]) -> frozenset[int]:
        seen = set(states)
        stack = list(seen)
        while stack:
            for target in self.epsilon[stack.pop()]:
                if target not in seen:
                    seen.add(target)
                    stack.append(target)
        return frozenset(seen)

    def step(self, states: frozenset[int], symbol: str) -> frozenset[int]:
        return self.closure(t for s in states for t in self.moves[s].get(symbol, ()))


# --------------------------------------------------------------------------------------
# The automaton the integrator carries
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ComponentAutomaton:
    """One DFA for all components of a job.

    A path's state starts at `start` (after E); each scattering vertex with symbol id
    s moves it to `transition[state, s]`; a path that reaches a light (by hitting an
    emitter, or by next-event estimation from this vertex) in state q belongs to
    component `emit[q]`, an index into `names`.
    """
    names: tuple[str, ...]            # user components in order, then "residual" last
    expressions: tuple[str, ...]      # normalised expressions ("" for residual)
    n_states: int
    start: int                        # state after reading E
    dead: int                         # no component can still match; emissions here go to residual
    transition: np.ndarray            # uint32 [n_states, 3]: next state on D, R, T
    emit: np.ndarray                  # uint32 [n_states]: component of a path that reads L here

    @property
    def residual(self) -> int:
        return len(self.names) - 1

    @property
    def components(self) -> list[tuple[str, str]]:
        """The user components as (name, normalised expression), residual excluded."""
        return list(zip(self.names[:-1], self.expressions[:-1]))

    def index(self, component: str) -> int:
        try:
            return self.names.index(component)
        except ValueError:
            raise LPEError(f"unknown component {component!r}; components are {', '.join(self.names)}") from None

    def run(self, symbols: str) -> str:
        """The component a complete path such as "EDRDL" belongs to."""
        if len(symbols) < 2 or symbols[0] != EYE or symbols[-1] != LIGHT:
            raise LPEError(f"path {symbols!r} must start with E and end with L")
        state = self.start
        for position, symbol in enumerate(symbols[1:-1], start=1):
            if symbol not in SYMBOL_ID:
                raise LPEError(f"path {symbols!r}, position {position}: {symbol!r} is not one of D R T")
            state = int(self.transition[state, SYMBOL_ID[symbol]])
        return self.names[int(self.emit[state])]

    def _shortest_words(self, origin: int, symbol_ids: list[int], max_vertices: int | None) -> dict[int, str]:
        """Every state reachable from `origin` over these symbols, with the shortest word
        that reaches it (breadth-first, so a bound on vertices cuts exactly the longer
        paths; ties go to the earlier symbol in D, R, T)."""
        words = {origin: ""}
        frontier = deque([origin])
        while frontier:
            state = frontier.popleft()
            if max_vertices is not None and len(words[state]) >= max_vertices:
                continue
            for symbol_id in symbol_ids:
                target = int(self.transition[state, symbol_id])
                if target not in words:
                    words[target] = words[state] + SYMBOLS[symbol_id]
                    frontier.append(target)
        return words

    def example_path(self, component: str, alphabet: set[str], light_reachable: bool = True,
                     nee_symbols: set[str] | None = None, max_vertices: int | None = None,
                     hide_emitters: bool = False) -> str | None:
        """The shortest path over these scattering symbols that ends in this component
        (such as "ERDL"), or None if no path can.

        A path reaches L by hitting an emitter after its last vertex — only where one
        is hittable (`light_reachable`: area lights, environment maps) — or by
        next-event estimation from its last vertex. Delta lights (point, spot,
        directional) are reached only the second way, so `EL` is impossible without a
        hittable emitter, and the last vertex must be a lobe that can be evaluated
        towards a light: one of `nee_symbols` (default the whole alphabet; delta lobes
        such as smooth glass cannot). `max_vertices`: the most scattering vertices a
        path may have (Mitsuba's max_depth - 1), None for no bound. `hide_emitters`:
        emitters seen directly from the eye are not drawn (Mitsuba's integrator flag).
        """
        index = self.index(component)
        alphabet = set(alphabet)
        unknown = alphabet - set(SYMBOLS)
        if unknown:
            raise LPEError(f"alphabet holds {sorted(unknown)}; scattering symbols are D R T")
        nee = alphabet if nee_symbols is None else set(nee_symbols) & alphabet
        symbol_ids = [SYMBOL_ID[s] for s in SYMBOLS if s in alphabet]
        nee_ids = [SYMBOL_ID[s] for s in SYMBOLS if s in nee]
        candidates = []
        for state, word in self._shortest_words(self.start, symbol_ids, max_vertices).items():
            if light_reachable and int(self.emit[state]) == index and (word or not hide_emitters):
                candidates.append(word)  # the path hits an emitter after its last vertex
            if max_vertices is None or len(word) < max_vertices:
                # next-event estimation from one more vertex whose lobe can face the light
                candidates.extend(word + SYMBOLS[s] for s in nee_ids if int(self.emit[self.transition[state, s]]) == index)
        if not candidates:
            return None
        return EYE + min(candidates, key=lambda word: (len(word), word)) + LIGHT

    def first_symbols(self, component: str, alphabet: set[str] | None = None) -> set[str]:
        """The first letters after E of this component's paths over `alphabet`:
        scattering symbols, and "L" if the directly seen light (`EL`) belongs to it."""
        index = self.index(component)
        alphabet = set(SYMBOLS) if alphabet is None else set(alphabet)
        first = {LIGHT} if int(self.emit[self.start]) == index else set()
        symbol_ids = [SYMBOL_ID[s] for s in SYMBOLS if s in alphabet]
        for symbol_id in symbol_ids:
            after_first = int(self.transition[self.start, symbol_id])
            if any(int(self.emit[q]) == index for q in self._shortest_words(after_first, symbol_ids, None)):
                first.add(SYMBOLS[symbol_id])
        return first

    def restrict(self, keep: Iterable[str]) -> "ComponentAutomaton":
        return restrict(self, keep)


def _validate(components: list[tuple[str, str]]) -> list[tuple[str, str, object]]:
    """Check names and parse expressions; return (name, normalised, tree) per component."""
    if isinstance(components, (str, bytes)) or not isinstance(components, (list, tuple)):
        raise LPEError("components must be a list of (name, expression) pairs")
    parsed = []
    seen: set[str] = set()
    for position, entry in enumerate(components):
        if not isinstance(entry, (list, tuple)) or len(entry) != 2:
            raise LPEError(f"component #{position} must be a (name, expression) pair, got {entry!r}")
        name, expression = entry
        if not isinstance(name, str) or not _NAME_PATTERN.match(name):
            raise LPEError(f"component name {name!r} must be identifier-like "
                           "(letters, digits, underscores; not starting with a digit)")
        if name in RESERVED_NAMES:
            reason = "it is always the last component" if name == RESIDUAL else "the frame file has a layer of that name"
            raise LPEError(f"component name {name!r} is reserved: {reason}")
        if name in RENDERER_AOV_NAMES:
            raise LPEError(f"component name {name!r} is reserved: the renderer writes a layer of that name")
        if name in _CHANNEL_NAMES:
            raise LPEError(f"component name {name!r} is reserved: the frame files give a layer of that name the "
                           "two channels of a motion (XY)")
        if name in seen:
            raise LPEError(f"component name {name!r} is used twice")
        seen.add(name)
        normalised, tree = parse_expression(expression)
        parsed.append((name, normalised, tree))
    return parsed


def _minimise(transition: list[list[int]], emit: list[int]) -> tuple[list[int], int]:
    """Moore's partition refinement; return (block of each state, number of blocks)."""
    labels = {value: index for index, value in enumerate(sorted(set(emit)))}
    block = [labels[value] for value in emit]
    count = len(labels)
    while True:
        signature = [(block[q], *(block[t] for t in transition[q])) for q in range(len(emit))]
        ids: dict[tuple, int] = {}
        refined = [ids.setdefault(sig, len(ids)) for sig in signature]
        if len(ids) == count:
            return refined, count
        block, count = refined, len(ids)


def compile_components(components: list[tuple[str, str]] | None = None) -> ComponentAutomaton:
    """Compile (name, expression) pairs (None: DEFAULT_COMPONENTS) into one minimal DFA."""
    parsed = _validate(DEFAULT_COMPONENTS if components is None else components)
    nfas = [_NFA.from_tree(tree) for _, _, tree in parsed]
    residual = len(parsed)

    # Subset construction over all components at once: a DFA state is the tuple of each
    # component's live NFA states. The all-empty tuple is the dead state; it is added
    # even when unreachable so every automaton has one.
    dead_key = tuple(frozenset() for _ in nfas)
    start_key = tuple(nfa.closure([nfa.start]) for nfa in nfas)
    keys = [start_key]
    number = {start_key: 0}
    transition: list[list[int]] = []
    position = 0
    while position < len(keys) or dead_key not in number:
        if position == len(keys):
            number[dead_key] = len(keys)
            keys.append(dead_key)
        key = keys[position]
        row = []
        for symbol in SYMBOLS:
            target = tuple(nfa.step(states, symbol) for nfa, states in zip(nfas, key))
            if target not in number:
                number[target] = len(keys)
                keys.append(target)
            row.append(number[target])
        transition.append(row)
        position += 1
    emit = [next((c for c, (nfa, states) in enumerate(zip(nfas, key)) if nfa.accept in states), residual)
            for key in keys]

    block, n_blocks = _minimise(transition, emit)
    # Number the minimal states breadth-first from start so the table reads in path
    # order; the dead state comes last when no path reaches it.
    order: list[int] = []
    placed: set[int] = set()
    queue = deque([block[0]])
    representative = {}
    for state, b in enumerate(block):
        representative.setdefault(b, state)
    placed.add(block[0])
    while queue:
        b = queue.popleft()
        order.append(b)
        for target in transition[representative[b]]:
            if block[target] not in placed:
                placed.add(block[target])
                queue.append(block[target])
    dead_block = block[number[dead_key]]
    if dead_block not in placed:
        order.append(dead_block)
    assert len(order) == n_blocks, "every minimal state is reachable from start or is the dead state"
    new_index = {b: i for i, b in enumerate(order)}

    table = np.array([[new_index[block[t]] for t in transition[representative[b]]] for b in order], dtype=np.uint32)
    emits = np.array([emit[representative[b]] for b in order], dtype=np.uint32)
    table.setflags(write=False)
    emits.setflags(write=False)
    return ComponentAutomaton(
        names=tuple(name for name, _, _ in parsed) + (RESIDUAL,),
        expressions=tuple(normalised for _, normalised, _ in parsed) + ("",),
        n_states=n_blocks,
        start=new_index[block[0]],
        dead=new_index[dead_block],
        transition=table,
        emit=emits,
    )


def restrict(automaton: ComponentAutomaton, keep: Iterable[str]) -> ComponentAutomaton:
    """The automaton of only the components in `keep` (in their original order).

    Meant for dropping components a scene cannot produce: no path ever matches such a
    component, so removing it moves no path and the remaining first-match order holds.
    `residual` is always kept; naming it in `keep` is allowed.
    """
    keep = list(keep)
    for name in keep:
        automaton.index(name)  # raises on unknown names
    wanted = set(keep)
    return compile_components([(name, expr) for name, expr in automaton.components if name in wanted])
