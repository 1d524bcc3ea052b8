"""The light-path-expression compiler on hand-written paths, against Python's `re`."""
from __future__ import annotations

import itertools
import random
import re

import numpy as np
import pytest

from services.render.lpe import (
    DEFAULT_COMPONENTS,
    RESIDUAL,
    SYMBOLS,
    LPEError,
    compile_components,
    parse_expression,
    restrict,
)


def produces(automaton, *args, **options) -> bool:
    """Whether any path ends in the component: `example_path` finds one."""
    return automaton.example_path(*args, **options) is not None


def reference_component(components: list[tuple[str, str]], path: str) -> str:
    """First component whose expression, read as a Python regex, matches the whole path."""
    for name, expression in components:
        normalised, _ = parse_expression(expression)
        pattern = re.sub(r"\[\^([DRT]*)\]", lambda m: "[" + "".join(s for s in SYMBOLS if s not in m.group(1)) + "]",
                         normalised).replace(".", "[DRT]")
        if re.fullmatch(pattern, path):
            return name
    return RESIDUAL


def all_paths(max_vertices: int):
    for length in range(max_vertices + 1):
        for vertices in itertools.product(SYMBOLS, repeat=length):
            yield "E" + "".join(vertices) + "L"


@pytest.fixture(scope="module")
def default():
    return compile_components()


@pytest.mark.parametrize("path, component", [
    ("EL", "emission"),
    ("EDL", "diffuse_direct"),
    ("EDDL", "diffuse_indirect"), ("EDRDL", "diffuse_indirect"), ("EDTL", "diffuse_indirect"),
    ("EDDDDDDL", "diffuse_indirect"),
    ("ERDL", "reflection"), ("ERRDL", "reflection"), ("ERDDL", "reflection"), ("ERDRL", "reflection"),
    ("ERDTTL", "reflection"),
    ("ETTDL", "transmission"), ("ETDL", "transmission"), ("ETTTTDRL", "transmission"),
    ("ERL", RESIDUAL), ("ETL", RESIDUAL), ("ETTL", RESIDUAL), ("ERTDL", RESIDUAL),
    ("ETRDL", RESIDUAL), ("ERTL", RESIDUAL), ("ERRRRL", RESIDUAL),
])
def test_default_components_route_known_paths(default, path, component):
    assert default.run(path) == component


def test_default_names_expressions_and_table(default):
    assert default.names == tuple(name for name, _ in DEFAULT_COMPONENTS) + (RESIDUAL,)
    assert default.expressions == ("EDL", "ED.+L", "ER+D.*L", "ET+D.*L", "EL", "")
    assert default.transition.shape == (default.n_states, 3)
    assert default.transition.dtype == np.uint32
    assert default.emit.shape == (default.n_states,)
    assert default.emit.dtype == np.uint32
    assert int(default.transition.max()) < default.n_states
    assert int(default.emit.max()) == default.residual == 5
    # start, after ED, after ED<any>, after ER+, after ER+D, after ET+, after ET+D, dead
    assert default.n_states == 8
    assert default.start == 0
    assert default.emit[default.start] == default.index("emission")


def test_dead_state_is_absorbing_and_emits_residual(default):
    assert list(default.transition[default.dead]) == [default.dead] * 3
    assert default.emit[default.dead] == default.residual
    # mixing R and T before the diffuse vertex leaves no user component alive
    state = default.start
    for symbol in "RT":
        state = int(default.transition[state, SYMBOLS.index(symbol)])
    assert state == default.dead


def test_dead_state_exists_when_unreachable():
    everything = compile_components([("all", "E.*L")])
    assert everything.emit[everything.dead] == everything.residual
    assert list(everything.transition[everything.dead]) == [everything.dead] * 3
    assert everything.dead != everything.start
    assert all(everything.run(path) == "all" for path in all_paths(4))


def test_only_the_dead_state_has_no_future_but_residual(default):
    """Minimal: every non-dead state can still reach some user component."""
    for state in range(default.n_states):
        seen, stack = {state}, [state]
        while stack:
            for target in default.transition[stack.pop()]:
                if int(target) not in seen:
                    seen.add(int(target))
                    stack.append(int(target))
        futures = {int(default.emit[q]) for q in seen}
        assert (futures == {default.residual}) == (state == default.dead)


def test_trailing_light_is_appended():
    automaton = compile_components([("direct", "ED"), ("rest", "ED.+")])
    assert automaton.expressions[:2] == ("EDL", "ED.+L")
    assert automaton.run("EDL") == "direct"
    assert automaton.run("EDRRL") == "rest"
    assert compile_components([("eye_only", "E")]).expressions[0] == "EL"


def test_alternation_and_grouping():
    automaton = compile_components([("glossy_first", "E(R|T)D.*L"), ("pair", "E(DR)+L")])
    assert automaton.run("ERDL") == "glossy_first"
    assert automaton.run("ETDDL") == "glossy_first"
    assert automaton.run("EDDL") == RESIDUAL
    assert automaton.run("EDRL") == "pair"
    assert automaton.run("EDRDRL") == "pair"
    assert automaton.run("EDRDL") == RESIDUAL
    nested = compile_components([("nested", "E((D|R)T|TT)L")])
    assert [nested.run(p) for p in ("EDTL", "ERTL", "ETTL", "ETL", "EDRTL")] == ["nested"] * 3 + [RESIDUAL] * 2


def test_plus_star_optional():
    automaton = compile_components([("opt", "ER?DL"), ("plus", "ET+L"), ("star", "ED*RL")])
    assert automaton.run("EDL") == "opt"
    assert automaton.run("ERDL") == "opt"
    assert automaton.run("ERRDL") == RESIDUAL
    assert automaton.run("ETL") == "plus"
    assert automaton.run("ETTTL") == "plus"
    assert automaton.run("EL") == RESIDUAL
    assert automaton.run("ERL") == "star"
    assert automaton.run("EDDDRL") == "star"


def test_sets_and_negated_sets():
    automaton = compile_components([("specular", "E[RT]+L"), ("not_t", "E[^T]DL")])
    assert automaton.run("ERTRL") == "specular"
    assert automaton.run("EDL") == RESIDUAL
    assert automaton.run("EDDL") == "not_t"
    assert automaton.run("ERDL") == "not_t"
    assert automaton.run("ETDL") == RESIDUAL


def test_dot_never_matches_light():
    automaton = compile_components([("one", "E.L")])
    assert automaton.run("EL") == RESIDUAL
    assert automaton.run("EDL") == "one"


def test_disjoint_by_order_first_wins():
    both = [("direct", "EDL"), ("any_diffuse", "ED.*L")]
    automaton = compile_components(both)
    assert automaton.run("EDL") == "direct"
    assert automaton.run("EDDL") == "any_diffuse"
    swapped = compile_components(both[::-1])
    assert swapped.run("EDL") == "any_diffuse"
    assert swapped.run("EDDL") == "any_diffuse"
    # the shadowed component can never be produced, even with every symbol available
    assert not produces(swapped, "direct", set(SYMBOLS))


FUZZ_COMPONENT_LISTS = [
    DEFAULT_COMPONENTS,
    [("a", "E(D|R)+L"), ("b", "ER*T?DL"), ("c", "E.*TL")],
    [("x", "E[^D]+D"), ("y", "ED(RT)*"), ("z", "E..?.?"), ("w", "E")],
    [("coat", "E(RD|D)L"), ("deep", "E.+D.+L"), ("glass", "ET+")],
]


@pytest.mark.parametrize("components", FUZZ_COMPONENT_LISTS)
def test_partition_agrees_with_regex_reference(components):
    automaton = compile_components(components)
    rng = random.Random(20150622)
    exhaustive = list(all_paths(5))
    sampled = ["E" + "".join(rng.choice(SYMBOLS) for _ in range(rng.randint(0, 8))) + "L" for _ in range(2000)]
    for path in exhaustive + sampled:
        assert automaton.run(path) == reference_component(components, path), path
    # the components seen on short paths are exactly the ones the automaton says it can produce
    seen = {automaton.run(path) for path in exhaustive}
    assert seen == {name for name in automaton.names if produces(automaton, name, set(SYMBOLS))}


def test_what_can_be_produced_by_alphabet_and_light(default):
    diffuse = {"D"}
    assert produces(default, "diffuse_direct", diffuse)
    assert produces(default, "diffuse_indirect", diffuse)
    assert not produces(default, "reflection", diffuse)
    assert not produces(default, "transmission", diffuse)
    assert not produces(default, RESIDUAL, diffuse)
    assert produces(default, "transmission", {"D", "T"})
    assert produces(default, RESIDUAL, {"D", "T"})  # ETL: a light seen through glass
    # only delta lights: nothing hits an emitter, so EL is impossible; NEE from D still works
    assert not produces(default, "emission", diffuse, light_reachable=False)
    assert produces(default, "diffuse_direct", diffuse, light_reachable=False)
    # glass and diffuse under a point light: ET+L needs the glass lobe to be evaluated
    # towards the light, which a delta lobe cannot; ET+D.*L ends at D and still can
    assert not produces(default, RESIDUAL, {"D", "T"}, light_reachable=False, nee_symbols={"D"})
    assert produces(default, "transmission", {"D", "T"}, light_reachable=False, nee_symbols={"D"})
    # max_depth 2 in Mitsuba (one scattering vertex): no indirect light
    assert not produces(default, "diffuse_indirect", diffuse, max_vertices=1)
    assert produces(default, "diffuse_direct", diffuse, max_vertices=1)
    assert not produces(default, "diffuse_direct", diffuse, max_vertices=0)
    assert produces(default, "emission", diffuse, max_vertices=0)
    with pytest.raises(LPEError, match="unknown component 'caustics'"):
        produces(default, "caustics", diffuse)
    with pytest.raises(LPEError, match="scattering symbols"):
        produces(default, "emission", {"L"})


def test_can_produce_agrees_with_enumeration(default):
    for alphabet in ({"D"}, {"R"}, {"D", "R"}, {"D", "T"}, {"R", "T"}, set(SYMBOLS)):
        for light_reachable in (True, False):
            produced = set()
            for length in range(7):
                for vertices in itertools.product(sorted(alphabet), repeat=length):
                    if light_reachable or length > 0:
                        produced.add(default.run("E" + "".join(vertices) + "L"))
            for name in default.names:
                assert produces(default, name, alphabet, light_reachable) == (name in produced), (alphabet, name)


def test_first_symbols(default):
    assert default.first_symbols("diffuse_direct") == {"D"}
    assert default.first_symbols("diffuse_indirect") == {"D"}
    assert default.first_symbols("reflection") == {"R"}
    assert default.first_symbols("transmission") == {"T"}
    assert default.first_symbols("emission") == {"L"}
    assert default.first_symbols(RESIDUAL) == {"R", "T"}
    assert default.first_symbols(RESIDUAL, {"D"}) == set()


def test_restrict_keeps_first_match_of_the_rest(default):
    trimmed = restrict(default, ["diffuse_direct", "diffuse_indirect", "emission", RESIDUAL])
    assert trimmed.names == ("diffuse_direct", "diffuse_indirect", "emission", RESIDUAL)
    assert trimmed.n_states < default.n_states
    for path in all_paths(5):
        expected = default.run(path)
        assert trimmed.run(path) == (expected if expected in trimmed.names else RESIDUAL)
    assert default.restrict(["emission"]).names == ("emission", RESIDUAL)
    with pytest.raises(LPEError, match="unknown component 'glass'"):
        restrict(default, ["glass"])


def test_only_residual():
    automaton = compile_components([])
    assert automaton.names == (RESIDUAL,)
    assert automaton.n_states == 1
    assert automaton.start == automaton.dead == 0
    assert automaton.run("EDRTL") == RESIDUAL


@pytest.mark.parametrize("expression, message", [
    ("", "empty expression"),
    ("DL", "position 0: an expression must start with E"),
    ("ED|RL", "position 0: every path starts at E"),
    ("E(DL", "position 4: group opened at position 1 is not closed"),
    ("ED)L", r"position 2: unexpected '\)'"),
    ("E*", "position 1: E cannot be repeated"),
    ("EL+", "position 2: L cannot be repeated"),
    ("E[DL]", "position 3: a set holds only scattering symbols"),
    ("E[DR", "set opened at position 1 is not closed"),
    ("E[^DRT]L", "position 1: set matches no symbol"),
    ("EDLD", "position 2: L .* only once, at the end"),
    ("ED(EL)", "position 3: E .* only once, at the start"),
    ("E()L", "position 2: empty alternative or group"),
    ("E(D|)L", "position 4: empty alternative"),
    ("E D X", "position 4: unknown symbol 'X'"),
    ("E+", "position 1: E cannot be repeated"),
    ("E|", "position 2: empty alternative"),
    ("E*D", "position 1: E cannot be repeated"),
    ("E?*", "position 1: E cannot be repeated"),
    ("ED**L", None),
])
def test_parse_errors_name_expression_and_position(expression, message):
    if message is None:  # a repeated repetition is still a regular expression
        assert compile_components([("ok", expression)]).run("EDDL") == "ok"
        return
    with pytest.raises(LPEError, match=message) as info:
        compile_components([("bad", expression)])
    assert repr(expression) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_whitespace_is_ignored_and_positions_count_it():
    automaton = compile_components([("spaced", "E D . + L")])
    assert automaton.expressions[0] == "ED.+L"
    with pytest.raises(LPEError, match="position 6: unknown symbol 'Q'"):
        compile_components([("bad", "E D . Q")])


@pytest.mark.parametrize("components, message", [
    ([("residual", "EDL")], "'residual' is reserved"),
    ([("albedo", "EDL")], "'albedo' is reserved: the frame file has a layer"),
    ([("primary_albedo", "EDL")], "'primary_albedo' is reserved: the renderer writes a layer"),
    ([("primary_emission", "EL")], "'primary_emission' is reserved: the renderer writes a layer"),
    ([("a", "EDL"), ("a", "ERL")], "'a' is used twice"),
    ([("diffuse.direct", "EDL")], "must be identifier-like"),
    ([("9lives", "EDL")], "must be identifier-like"),
    ([("", "EDL")], "must be identifier-like"),
    ([("a", "EDL", "extra")], "must be a \\(name, expression\\) pair"),
    ([("a", 3)], "must be a string"),
    ("EDL", "must be a list"),
])
def test_component_list_errors(components, message):
    with pytest.raises(LPEError, match=message):
        compile_components(components)


def test_tables_are_read_only(default):
    with pytest.raises(ValueError):
        default.transition[0, 0] = 1
    with pytest.raises(ValueError):
        default.emit[0] = 0


def test_run_rejects_malformed_paths(default):
    with pytest.raises(LPEError, match="must start with E and end with L"):
        default.run("EDD")
    with pytest.raises(LPEError, match="position 2: 'X' is not one of D R T"):
        default.run("EDXL")


def test_example_path_is_the_shortest_witness(default):
    assert default.example_path("reflection", {"D", "R"}) == "ERDL"
    assert default.example_path("diffuse_indirect", {"D"}) == "EDDL"
    assert default.example_path(RESIDUAL, {"D", "T"}) == "ETL"
    assert default.example_path(RESIDUAL, {"D", "T"}, light_reachable=False) == "ETL"
    assert default.example_path(RESIDUAL, {"D", "T"}, light_reachable=False, nee_symbols={"D"}) is None
    assert default.example_path(RESIDUAL, {"D", "R", "T"}, light_reachable=False, nee_symbols={"D"}) == "ERTDL"
    assert default.example_path("transmission", {"D", "T"}, max_vertices=1) is None
    assert default.example_path("emission", set()) == "EL"
    for name in default.names:
        path = default.example_path(name, set(SYMBOLS))
        assert default.run(path) == name


def test_hidden_emitters_remove_only_the_directly_seen_light(default):
    assert not produces(default, "emission", {"D"}, hide_emitters=True)
    assert produces(default, "diffuse_direct", {"D"}, hide_emitters=True)
    assert default.example_path(RESIDUAL, {"R"}, hide_emitters=True) == "ERL"
