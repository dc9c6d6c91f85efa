"""Language commands for a scene, following the paper's templates.

"Fetch / Give me [obj]" and "Place / Move [obj1] [left | right | in front | behind | inside | up]
of [obj2]", written in natural English, e.g. "Place the shiny red mug to the left of the blue
bowl." or "Give me the can.". Objects are referred to by the shortest phrase that picks them out
uniquely in their scene (noun, then colour or material, then both). The noun is the object's
``noun`` where it has one (a user mesh: its file stem in words, "milk carton"; ``ObjectAsset.noun``),
else its category, so a command names an object as ``ObjectAsset.phrase`` (``info["phrases"]``) does.
"""
from __future__ import annotations

from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol

import numpy as np

from defcorn_env.errors import InfeasibleCommandError

RELATIONS: tuple[str, ...] = ("left", "right", "front", "behind", "inside", "up")
"""Spatial relations of the place templates, in canonical order."""

RELATION_PHRASES: Mapping[str, str] = {
    "left": "to the left of",
    "right": "to the right of",
    "front": "in front of",
    "behind": "behind",
    "inside": "inside",
    "up": "on top of",
}
"""The English surface form of each relation, as it appears in a command's text."""

TEMPLATES: tuple[str, ...] = ("fetch", "give") + tuple(f"place_{r}" for r in RELATIONS)
"""The eight template keys: ``fetch``, ``give`` and ``place_<relation>`` for each relation."""

_PLACE_VERBS = ("Place", "Move")


class Describable(Protocol):
    """What a command needs to know about an object (duck-typed)."""

    category: str  # bowl, bottle, cup, can, mug, camera, or "object"
    colour_name: str  # e.g. "red"
    material: str  # "matte" | "shiny" | "transparent"
    # optional ``noun``: what the object is called (ObjectAsset.noun; absent: the category)


def object_noun(obj: Describable) -> str:
    """What a command calls ``obj``: its ``noun`` attribute (a user mesh's file stem in words) or its category."""
    return getattr(obj, "noun", None) or obj.category


def template_relation(template: str) -> str | None:
    """The relation of a place template (``"place_up"`` -> ``"up"``); None for fetch / give.

    Raises InfeasibleCommandError for a key not in TEMPLATES.
    """
    if template not in TEMPLATES:
        raise InfeasibleCommandError(f"unknown template {template!r}; expected one of {TEMPLATES}")
    return template.removeprefix("place_") if template.startswith("place_") else None


@dataclass(frozen=True)
class Command:
    """One language command and the scene indices it refers to.

    ``goal_index``, ``goal_phrase`` and ``relation`` are None exactly for fetch / give commands.
    """

    text: str
    template: str
    target_index: int
    target_phrase: str
    goal_index: int | None
    goal_phrase: str | None
    relation: str | None

    def __post_init__(self) -> None:
        relation = template_relation(self.template)
        if self.relation != relation:
            raise InfeasibleCommandError(
                f"template {self.template!r} needs relation {relation!r}, got {self.relation!r}")
        needs_goal = relation is not None
        if (self.goal_index is None) == needs_goal or (self.goal_phrase is None) == needs_goal:
            raise InfeasibleCommandError(
                f"template {self.template!r} {'needs' if relation else 'takes no'} goal object")
        if self.goal_index is not None and self.goal_index == self.target_index:
            raise InfeasibleCommandError("the goal object must differ from the target object")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form of the command."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Command:
        """Inverse of ``to_dict``; raises InfeasibleCommandError on missing fields."""
        missing = [f.name for f in fields(cls) if f.name not in data]
        if missing:
            raise InfeasibleCommandError(f"command dict lacks fields {missing}")
        return cls(**{f.name: data[f.name] for f in fields(cls)})


def _phrase(category: str, colour: str | None = None, material: str | None = None) -> str:
    return " ".join(w for w in ("the", material, colour, category) if w is not None)


def referring_phrases(objects: Sequence[Describable]) -> list[str | None]:
    """For each object, the shortest noun phrase that identifies it uniquely among ``objects``.

    "the mug" if its noun (``object_noun``: the category, or a user mesh's name) is unique; else
    "the red mug" if its colour is unique among objects of that noun, else "the shiny mug" if its
    material is; else "the shiny red mug" if that pair is unique; else None (the object cannot be
    referred to unambiguously). Returns a list of length ``len(objects)``.
    """
    keys = [(object_noun(o), o.colour_name, o.material) for o in objects]
    phrases: list[str | None] = []
    for noun, colour, material in keys:
        peers = [k for k in keys if k[0] == noun]
        if len(peers) == 1:
            phrases.append(_phrase(noun))
        elif sum(k[1] == colour for k in peers) == 1:
            phrases.append(_phrase(noun, colour=colour))
        elif sum(k[2] == material for k in peers) == 1:
            phrases.append(_phrase(noun, material=material))
        elif peers.count((noun, colour, material)) == 1:
            phrases.append(_phrase(noun, colour=colour, material=material))
        else:
            phrases.append(None)
    return phrases


def _candidates(
    template: str,
    describable: Sequence[int],
    relations_of: Callable[[int, int], Collection[str]],
) -> list[tuple[int, int | None]]:
    """All (target, goal) index pairs for which ``template`` can be instantiated."""
    relation = template_relation(template)
    if relation is None:
        return [(t, None) for t in describable]
    return [(t, g) for t in describable for g in describable
            if g != t and relation in relations_of(t, g)]


def sample_command(
    objects: Sequence[Describable],
    rng: np.random.Generator,
    feasible_relations: Callable[[int, int], Collection[str]],
    template: str | None = None,
) -> Command:
    """Draw a random command for the scene ``objects``.

    The template is ``template`` if given, else uniform over the templates that can be
    instantiated in this scene. The target (and, for place templates, the goal ≠ target) are
    drawn uniformly among objects with a unique referring phrase, such that the template's
    relation is in ``feasible_relations(target_index, goal_index)``. For place templates the
    verb ("Place" or "Move") is drawn uniformly. The result depends only on the inputs and the
    state of ``rng``.

    Raises InfeasibleCommandError when no object (pair) fits the requested template, or no
    template at all fits when ``template`` is None.
    """
    named = {i: p for i, p in enumerate(referring_phrases(objects)) if p is not None}
    describable = list(named)
    cache: dict[tuple[int, int], frozenset[str]] = {}

    def relations_of(t: int, g: int) -> frozenset[str]:
        if (t, g) not in cache:
            cache[(t, g)] = frozenset(feasible_relations(t, g))
        return cache[(t, g)]

    if template is not None:
        options = {template: _candidates(template, describable, relations_of)}
        if not options[template]:
            raise InfeasibleCommandError(
                f"no {template!r} command fits this scene of {len(objects)} objects "
                f"({len(describable)} uniquely describable)")
    else:
        options = {k: c for k in TEMPLATES if (c := _candidates(k, describable, relations_of))}
        if not options:
            raise InfeasibleCommandError(
                f"no command fits this scene of {len(objects)} objects "
                f"({len(describable)} uniquely describable)")
    keys = list(options)
    chosen = keys[int(rng.integers(len(keys)))]
    pairs = options[chosen]
    target, goal = pairs[int(rng.integers(len(pairs)))]
    target_phrase = named[target]
    relation = template_relation(chosen)
    if relation is None:
        verb = "Fetch" if chosen == "fetch" else "Give me"
        return Command(f"{verb} {target_phrase}.", chosen, target, target_phrase, None, None, None)
    assert goal is not None  # place templates always pair the target with a goal
    goal_phrase = named[goal]
    verb = _PLACE_VERBS[int(rng.integers(len(_PLACE_VERBS)))]
    text = f"{verb} {target_phrase} {RELATION_PHRASES[relation]} {goal_phrase}."
    return Command(text, chosen, target, target_phrase, goal, goal_phrase, relation)
