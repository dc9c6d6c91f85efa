"""Command generation: unique referring phrases, templates, determinism, infeasible scenes."""
import re
from types import SimpleNamespace

import numpy as np
import pytest

from defcorn_env.errors import InfeasibleCommandError
from defcorn_env.tasks.commands import (
    RELATIONS,
    TEMPLATES,
    Command,
    referring_phrases,
    sample_command,
)


def obj(category, colour, material):
    return SimpleNamespace(category=category, colour_name=colour, material=material)


SCENE = [obj("mug", "red", "shiny"), obj("mug", "red", "matte"), obj("mug", "blue", "shiny"),
         obj("bowl", "blue", "matte"), obj("can", "green", "transparent")]


def all_relations(t, g):
    return RELATIONS


def test_templates_and_relations():
    assert TEMPLATES == ("fetch", "give", "place_left", "place_right", "place_front",
                         "place_behind", "place_inside", "place_up")
    assert len(set(TEMPLATES)) == 8


def test_referring_phrases_are_shortest_and_unique():
    phrases = referring_phrases(SCENE)
    assert phrases == ["the shiny red mug", "the matte mug", "the blue mug", "the bowl", "the can"]
    assert len(set(phrases)) == len(phrases)


def test_colour_is_preferred_over_material():
    phrases = referring_phrases([obj("cup", "red", "shiny"), obj("cup", "blue", "matte")])
    assert phrases == ["the red cup", "the blue cup"]


def test_indistinguishable_objects_get_none():
    phrases = referring_phrases([obj("mug", "red", "shiny"), obj("mug", "red", "shiny"),
                                 obj("mug", "red", "matte")])
    assert phrases == [None, None, "the matte mug"]


def test_every_template_and_verb_is_reachable():
    rng = np.random.default_rng(0)
    commands = [sample_command(SCENE, rng, all_relations) for _ in range(400)]
    assert {c.template for c in commands} == set(TEMPLATES)
    verbs = {c.text.split()[0] for c in commands}
    assert verbs == {"Fetch", "Give", "Place", "Move"}


def test_text_matches_its_fields():
    rng = np.random.default_rng(3)
    surface = {"left": "to the left of", "right": "to the right of", "front": "in front of",
               "behind": "behind", "inside": "inside", "up": "on top of"}
    phrases = referring_phrases(SCENE)
    for template in TEMPLATES:
        c = sample_command(SCENE, rng, all_relations, template=template)
        assert c.template == template and c.target_phrase == phrases[c.target_index]
        if template == "fetch":
            assert c.text == f"Fetch {c.target_phrase}." and c.goal_index is None
        elif template == "give":
            assert c.text == f"Give me {c.target_phrase}." and c.relation is None
        else:
            assert c.relation == template.removeprefix("place_")
            assert c.goal_index != c.target_index and c.goal_phrase == phrases[c.goal_index]
            assert re.fullmatch(rf"(Place|Move) {c.target_phrase} {surface[c.relation]} "
                                rf"{c.goal_phrase}\.", c.text)


def test_same_seed_same_commands():
    rng_a, rng_b = np.random.default_rng(11), np.random.default_rng(11)
    a = [sample_command(SCENE, rng_a, all_relations) for _ in range(20)]
    b = [sample_command(SCENE, rng_b, all_relations) for _ in range(20)]
    assert a == b
    assert len({c.text for c in a}) > 5


def test_goal_relation_comes_from_feasible_relations():
    allowed = {(4, 3): ("inside",), (0, 4): ("up", "left")}
    calls = []

    def feasible(t, g):
        calls.append((t, g))
        return allowed.get((t, g), ())

    rng = np.random.default_rng(1)
    for _ in range(50):
        c = sample_command(SCENE, rng, feasible)
        if c.relation is not None:
            assert c.relation in allowed[(c.target_index, c.goal_index)]
    assert (3, 4) in calls
    c = sample_command(SCENE, rng, feasible, template="place_inside")
    assert (c.target_index, c.goal_index, c.text.split()[1:]) == (
        4, 3, ["the", "can", "inside", "the", "bowl."])


def test_only_uniquely_describable_objects_are_used():
    scene = [obj("mug", "red", "shiny"), obj("mug", "red", "shiny"), obj("bowl", "blue", "matte"),
             obj("can", "red", "matte")]
    rng = np.random.default_rng(2)
    for _ in range(50):
        c = sample_command(scene, rng, all_relations)
        assert c.target_index in (2, 3) and c.goal_index in (None, 2, 3)


def test_without_feasible_relations_only_fetch_and_give_remain():
    rng = np.random.default_rng(5)
    templates = {sample_command(SCENE, rng, lambda t, g: ()).template for _ in range(40)}
    assert templates == {"fetch", "give"}


def test_infeasible_scenes_raise_clear_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(InfeasibleCommandError, match="'place_left'.*1 objects"):
        sample_command([obj("mug", "red", "shiny")], rng, all_relations, template="place_left")
    twins = [obj("mug", "red", "shiny")] * 2
    with pytest.raises(InfeasibleCommandError, match="0 uniquely describable"):
        sample_command(twins, rng, all_relations)
    with pytest.raises(InfeasibleCommandError, match="unknown template"):
        sample_command(SCENE, rng, all_relations, template="place_under")


def test_command_dict_round_trip_and_validation():
    c = sample_command(SCENE, np.random.default_rng(4), all_relations, template="place_up")
    assert Command.from_dict(c.to_dict()) == c
    with pytest.raises(InfeasibleCommandError, match="lacks"):
        Command.from_dict({"text": "Fetch the can."})
    with pytest.raises(InfeasibleCommandError, match="relation"):
        Command("Fetch the can.", "fetch", 4, "the can", None, None, "left")
    with pytest.raises(InfeasibleCommandError, match="goal"):
        Command("Place the can.", "place_up", 4, "the can", None, None, "up")
    with pytest.raises(InfeasibleCommandError, match="differ"):
        Command("Place the can on top of the can.", "place_up", 4, "the can", 4, "the can", "up")


def test_objects_are_named_by_their_noun_where_they_have_one():
    # user meshes: category "object", named by their file stems; two cans told apart by colour
    scene = [SimpleNamespace(category="object", noun="milk carton", colour_name="white", material="matte"),
             SimpleNamespace(category="object", noun="funnel", colour_name="red", material="matte"),
             SimpleNamespace(category="can", noun="can", colour_name="red", material="matte"),
             SimpleNamespace(category="can", noun="can", colour_name="blue", material="matte"),
             obj("mug", "red", "shiny")]  # no noun: its category
    assert referring_phrases(scene) == ["the milk carton", "the funnel", "the red can", "the blue can", "the mug"]
    command = sample_command(scene[:2], np.random.default_rng(0), all_relations, template="place_left")
    assert re.fullmatch(r"(Place|Move) the (milk carton|funnel) to the left of the (milk carton|funnel)\.",
                        command.text), command.text
