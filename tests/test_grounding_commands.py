"""Command parser: every command the env generates, the paper's templates and their variants, errors."""
import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from defcorn_agent.grounding.commands import (
    RELATION_PHRASES, SUPPORTED_FORMS, CommandError, ParsedCommand, parse_command,
)
from defcorn_env.objects import CATEGORIES, COLOURS, MATERIALS
from defcorn_env.tasks.commands import RELATION_PHRASES as ENV_RELATION_PHRASES
from defcorn_env.tasks.commands import RELATIONS, TEMPLATES, sample_command


def test_relation_names_are_the_envs_and_cover_its_phrasing():
    assert tuple(RELATION_PHRASES) == RELATIONS
    for relation, phrase in ENV_RELATION_PHRASES.items():
        assert phrase in RELATION_PHRASES[relation]


def test_every_command_the_env_generates_parses_back():
    rng = np.random.default_rng(0)
    colours = tuple(COLOURS)
    templates = set()
    for _ in range(60):
        objects = [SimpleNamespace(category=CATEGORIES[rng.integers(len(CATEGORIES))],
                                   colour_name=colours[rng.integers(len(colours))],
                                   material=MATERIALS[rng.integers(len(MATERIALS))]) for _ in range(6)]
        for _ in range(10):
            command = sample_command(objects, rng, lambda t, g: RELATIONS)
            templates.add(command.template)
            parsed = parse_command(command.text)
            assert parsed.target == command.target_phrase.removeprefix("the ")
            assert parsed.goal == (command.goal_phrase and command.goal_phrase.removeprefix("the "))
            assert parsed.relation == command.relation
            assert parsed.text == command.text
    assert templates == set(TEMPLATES)


@pytest.mark.parametrize("text, target, goal, relation", [
    ("Fetch the can.", "can", None, None),
    ("fetch can", "can", None, None),
    ("Give me the shiny red mug!", "shiny red mug", None, None),
    ("GIVE ME A TRANSPARENT BOTTLE", "transparent bottle", None, None),
    ("  please   give me an orange bowl , please ", "orange bowl", None, None),
    ("Bring me the camera?", "camera", None, None),
    ("hand me the matte grey camera", "matte grey camera", None, None),
    ("Fetch me the blue cup.", "blue cup", None, None),
    ("Place the red mug left of the bowl.", "red mug", "bowl", "left"),
    ("Move the cup to the left of the camera", "cup", "camera", "left"),
    ("place the can on the right side of a bowl", "can", "bowl", "right"),
    ("Place the mug right of the bowl", "mug", "bowl", "right"),
    ("Move the blue mug in front of the bowl.", "blue mug", "bowl", "front"),
    ("place the can front of the cup", "can", "cup", "front"),
    ("Put the mug behind the red bowl.", "mug", "red bowl", "behind"),
    ("place the cup in back of the can", "cup", "can", "behind"),
    ("Place the can inside the bowl.", "can", "bowl", "inside"),
    ("move the can into the mug", "can", "mug", "inside"),
    ("place the can in the bowl", "can", "bowl", "inside"),
    ("Place the can up of the bowl", "can", "bowl", "up"),
    ("PLACE A MUG ON TOP OF THE BOWL!", "mug", "bowl", "up"),
    ("put the can on the bowl please", "can", "bowl", "up"),
    ("Place the bottle onto the shiny camera.", "bottle", "shiny camera", "up"),
    ("Move\tthe  can   to the   left  of the bowl", "can", "bowl", "left"),
    # words people use: a polite frame, more fetch verbs, a closing "for me" / "please"
    ("Could you hand me the blue bottle?", "blue bottle", None, None),
    ("can you give me the shiny mug", "shiny mug", None, None),
    ("Please bring me the red can.", "red can", None, None),
    ("Would you pass me a cup, please?", "cup", None, None),
    ("could you please pass me the matte bowl for me", "matte bowl", None, None),
    ("Pick up the mug.", "mug", None, None),
    ("pick up a transparent bottle please", "transparent bottle", None, None),
    ("Grab the camera!", "camera", None, None),
    ("Can you grab the green cup for me?", "green cup", None, None),
    ("Could you put the mug on top of the bowl?", "mug", "bowl", "up"),
    ("Please put the can to the right of the cup, please.", "can", "cup", "right"),
    ("Fetch the can ...", "can", None, None),
])
def test_templates_and_variants(text, target, goal, relation):
    assert parse_command(text) == ParsedCommand(text, target, goal, relation)


@pytest.mark.parametrize("relation", RELATIONS)
def test_every_relation_phrase_maps_to_its_relation(relation):
    for phrase in RELATION_PHRASES[relation]:
        parsed = parse_command(f"Move the red mug {phrase} the shiny blue bowl.")
        assert (parsed.target, parsed.goal, parsed.relation) == ("red mug", "shiny blue bowl", relation)


def test_phrases_and_frozen():
    fetch, place = parse_command("Fetch the can."), parse_command("Place the can inside the bowl.")
    assert fetch.phrases == ("can",) and place.phrases == ("can", "bowl")
    with pytest.raises(dataclasses.FrozenInstanceError):
        fetch.target = "mug"


@pytest.mark.parametrize("text, reason", [
    ("", "empty command"),
    ("   \t ", "empty command"),
    ("?!", "empty command"),
    ("Dance with the mug.", "none of the supported verbs"),
    ("Give the mug", "none of the supported verbs"),
    ("Fetch", "no target object"),
    ("Fetch the.", "no target object"),
    ("Give me the mug on top of the bowl", "no relation"),
    ("Place", "no target object"),
    ("Place the mug.", "no spatial relation"),
    ("Place the mug next to the bowl", "'next to' is not a supported relation"),
    ("Put the mug next to the bowl.", "'next to' is not a supported relation; the six supported ones are left "
                                      "('to the left of'), right ('to the right of'), front ('in front of'), behind "
                                      "('behind'), inside ('inside of'), up ('on top of')"),
    ("Put the can under the camera", "'under' is not a supported relation"),
    ("Could you place the cup beside the bowl?", "'beside' is not a supported relation"),
    ("Fetch the mug next to the bowl", "no relation"),
    ("Fetch the mug and the can.", "one target object is expected, 'mug and the can' names more than one"),
    ("Give me the mug, the can", "one target object is expected"),
    ("Grab the red mug or the blue cup", "one target object is expected"),
    ("Put the mug and the can in the bowl", "one target object is expected"),
    ("Place the mug on the bowl and the cup", "one goal object is expected"),
    ("Could you dance with the mug?", "none of the supported verbs"),
    ("Pick the mug up", "none of the supported verbs"),
    ("Place the mug to the left of", "no goal object"),
    ("Move to the left of the bowl", "no target object"),
    ("Place the mug to the left of the bowl behind the can", "exactly one relation"),
])
def test_other_forms_raise_with_the_supported_forms(text, reason):
    with pytest.raises(CommandError) as info:
        parse_command(text)
    message = str(info.value)
    assert reason in message and repr(text) in message and SUPPORTED_FORMS in message
    for form in ("Fetch [obj]", "Give me [obj]", "Place [obj1] [relation] [obj2]", "Move", "'to the left of'",
                 "'in front of'", "'behind'", "'inside'", "'on top of'"):
        assert form in message
    assert isinstance(info.value, ValueError)


def test_non_string_raises():
    with pytest.raises(CommandError, match="must be a string"):
        parse_command(None)
