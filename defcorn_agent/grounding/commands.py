"""Parse a language command of the paper's templates into object phrases and a spatial relation.

    "Fetch / Give me [obj]"
    "Place / Move [obj1] [left | right | in front | behind | inside | up] of [obj2]"

with the usual variants: any case, articles ("the", "a", "an"), surrounding punctuation, a polite
frame ("please", "could / can / would / will you", a closing "for me" or "please"), the fetch verbs
"bring me / get me / hand me / pass me / fetch me / pick up / grab", the place verb "put", and the
relation phrasings "to the left of", "on the right side of", "in front of", "in back of", "inside
of", "into", "on top of", "onto", "above", ... Relations come back under the env's canonical names
(``defcorn_env.tasks.commands.RELATIONS``), so every command the env generates parses back to its
phrases (without the article) and relation. Relations outside those six ("next to", "under", ...:
"next to" is left or right, and the parser does not guess) and two objects where one is expected
("the mug and the can") raise ``CommandError`` saying so.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from defcorn_agent.errors import DefcornAgentError
from defcorn_env.objects import CATEGORIES, COLOURS, MATERIALS

VOCABULARY = tuple(CATEGORIES) + tuple(COLOURS) + tuple(MATERIALS)
"""The words of the shipped CLIP's captions: object phrases are made of these (``check_vocabulary``)."""


class CommandError(DefcornAgentError, ValueError):
    """A command that matches none of the supported forms (the message lists them)."""


class UnknownPhraseError(CommandError):
    """An object phrase with words the grounding model does not know (the message lists the known ones)."""


_FETCH_VERBS = ("give me", "fetch me", "bring me", "get me", "hand me", "pass me", "fetch", "pick up", "grab")
_PLACE_VERBS = ("place", "move", "put")
RELATION_PHRASES: dict[str, tuple[str, ...]] = {  # keys: the env's RELATIONS
    "left": ("to the left of", "to the left side of", "on the left of", "on the left side of", "left of"),
    "right": ("to the right of", "to the right side of", "on the right of", "on the right side of", "right of"),
    "front": ("in front of", "to the front of", "front of"),
    "behind": ("behind", "in back of", "to the back of", "at the back of"),
    "inside": ("inside of", "inside", "into", "in"),
    "up": ("on top of", "up of", "up on", "onto", "on to", "atop", "above", "on"),
}
UNSUPPORTED_RELATIONS = ("next to", "beside", "besides", "near", "close to", "by", "under", "underneath", "below",
                         "beneath", "between", "around", "across from", "opposite", "over")
"""Spatial phrases a place command may use that name none of the six relations (``CommandError``)."""
_ARTICLES = ("the", "a", "an")
_CONJUNCTIONS = ("and", "or", "plus", "&")  # an object phrase with one of these names several objects

SUPPORTED_FORMS = (
    "'Fetch [obj]' or 'Give me [obj]' (also: fetch me, bring me, get me, hand me, pass me, pick up, grab); "
    "'Place [obj1] [relation] [obj2]' or 'Move ...' (also: put) with relation one of "
    + "; ".join(f"{r}: {' / '.join(repr(p) for p in ps)}" for r, ps in RELATION_PHRASES.items())
    + ". One object each. Case, articles, 'please', 'could you' / 'can you', a closing 'for me' and"
    " punctuation are free; e.g. 'Place the red mug to the left of the bowl.', 'Could you hand me the blue bottle?'"
)


def _alternation(phrases) -> str:
    """A regex alternative of the phrases, longest first (so "in front of" wins over "in")."""
    return "|".join(re.escape(p) for p in sorted(phrases, key=len, reverse=True))


_RELATION_OF = {p: r for r, ps in RELATION_PHRASES.items() for p in ps}
_FETCH = re.compile(rf"(?:{_alternation(_FETCH_VERBS)})(?: (?P<target>.*))?")
_PLACE = re.compile(rf"(?:{_alternation(_PLACE_VERBS)})(?: (?P<rest>.*))?")
_RELATION = re.compile(rf"(?<!\S)(?:{_alternation(_RELATION_OF)})(?!\S)")
_UNSUPPORTED_RELATION = re.compile(rf"(?<!\S)(?:{_alternation(UNSUPPORTED_RELATIONS)})(?!\S)")
_POLITE = re.compile(r"(?:please )?(?:(?:could|can|would|will) you )?(?:please )?(?P<body>.*?)(?: for me)?(?: please)?")


@dataclass(frozen=True)
class ParsedCommand:
    """A parsed command: object phrases lower-case without articles ("shiny red mug").

    ``goal`` and ``relation`` (one of the env's RELATIONS) are None exactly for fetch commands.
    """

    text: str
    target: str
    goal: str | None = None
    relation: str | None = None

    @property
    def phrases(self) -> tuple[str, ...]:
        """(target,) or (target, goal): what the text encoder embeds."""
        return (self.target,) if self.goal is None else (self.target, self.goal)


def _fail(text: str, reason: str) -> CommandError:
    return CommandError(f"cannot parse command {text!r}: {reason}. Supported forms: {SUPPORTED_FORMS}")


def _object_phrase(text: str, words: str, role: str) -> str:
    """``words`` without leading articles; CommandError if they name no object or more than one."""
    tokens = words.split()
    while tokens and tokens[0] in _ARTICLES:
        tokens = tokens[1:]
    if not tokens:
        raise _fail(text, f"no {role} object named")
    if set(tokens) & set(_CONJUNCTIONS + _ARTICLES):
        raise _fail(text, f"one {role} object is expected, {' '.join(tokens)!r} names more than one")
    return " ".join(tokens)


def parse_command(text: str) -> ParsedCommand:
    """The target / goal phrases and relation of ``text``; raises CommandError for any other form."""
    if not isinstance(text, str):
        raise CommandError(f"a command must be a string, got {type(text).__name__}. Supported forms: {SUPPORTED_FORMS}")
    cleaned = " ".join(re.sub(r"[.!?,;:\"]+", " ", text.lower()).split())   # single spaces from here on
    if not cleaned:
        raise _fail(text, "empty command")
    body = _POLITE.fullmatch(cleaned).group("body")
    if match := _FETCH.fullmatch(body):
        words = match.group("target") or ""
        if _RELATION.search(words) or _UNSUPPORTED_RELATION.search(words):
            raise _fail(text, "a fetch command names one object and no relation")
        return ParsedCommand(text, _object_phrase(text, words, "target"))
    if match := _PLACE.fullmatch(body):
        rest = match.group("rest") or ""
        if unsupported := _UNSUPPORTED_RELATION.search(rest):
            raise _fail(text, f"{unsupported.group()!r} is not a supported relation; the six supported ones are "
                        + ", ".join(f"{r} ({ps[0]!r})" for r, ps in RELATION_PHRASES.items()))
        relation = _RELATION.search(rest)
        if relation is None:
            raise _fail(text, "no spatial relation between the two objects" if rest else "no target object named")
        if _RELATION.search(rest, relation.end()):
            raise _fail(text, "a place command has exactly one relation")
        target = _object_phrase(text, rest[:relation.start()], "target")
        goal = _object_phrase(text, rest[relation.end():], "goal")
        return ParsedCommand(text, target, goal, _RELATION_OF[relation.group()])
    raise _fail(text, "it starts with none of the supported verbs")


def check_vocabulary(parsed: ParsedCommand, vocabulary) -> ParsedCommand:
    """``parsed`` if every word of its object phrases is in ``vocabulary`` (an iterable of lower-case
    words, e.g. the colours, materials and categories the shipped CLIP was trained on); else
    UnknownPhraseError naming the unknown words and listing the known ones."""
    known = frozenset(vocabulary)
    unknown = [w for phrase in parsed.phrases for w in phrase.split() if w not in known]
    if unknown:
        raise UnknownPhraseError(
            f"command {parsed.text!r} names {', '.join(repr(w) for w in dict.fromkeys(unknown))}, which the "
            f"grounding model does not know; object phrases are made of: {', '.join(sorted(known))}")
    return parsed
