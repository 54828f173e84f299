"""The command grammar: ``command = action object [preposition target]``.

Lower case, single spaces, no articles. ``action`` is one of the ten primitives; single-object
primitives (touch, pick, push, pull, drop, open, close) name only the object; transfer primitives
(move, put, pour) add ``preposition target`` when the clip has a target. Object and target are canonical
names from :mod:`v2c_data.objects`, so free text is normalised on the way in.

>>> render_command("put", "apple", "into", "bowl")
'put apple into bowl'
>>> render_command("pick", "spoon", "from", "table")
'pick spoon'
>>> parse_command("Put a red apple into the bowl")
Command(action='put', object='apple', preposition='into', target='bowl')
>>> parse_command("fly kite")
Traceback (most recent call last):
...
v2c_data.commands.CommandError: 'fly kite': action 'fly' is not one of the ten primitives (touch, pick, ...)
"""

from __future__ import annotations

from dataclasses import dataclass

from rapidfuzz import process

from v2c_data.errors import V2CError
from v2c_data.objects import normalize
from v2c_data.schema import PRIMITIVES, TRANSFER_PRIMITIVES

PREPOSITIONS: tuple[str, ...] = (
    "into", "onto", "on", "in", "next to", "behind", "in front of", "underneath", "under", "over",
    "out of", "off", "from", "towards", "away from", "closer to", "to", "with",
)  # fmt: skip
"""Prepositions a transfer command may use (the union of those in ``annotations/ssv2_templates.csv``)."""


DEFAULT_PREPOSITIONS: dict[str, str] = {"put": "onto", "pour": "into", "move": "to"}
"""The preposition of a transfer command that names a target but no preposition: the most frequent one of
that primitive's SSv2 templates with a target. The one policy of ingest sidecars, reviews and predictions."""


class CommandError(V2CError, ValueError):
    """Text or fields that are not a command of the grammar; ``field`` names the bad field, when one is."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Command:
    """A parsed command. Not mutated in place: build a new one to change a part."""

    action: str
    object: str | None
    preposition: str | None = None
    target: str | None = None

    @property
    def text(self) -> str:
        return render_command(self.action, self.object, self.preposition, self.target)


def render_command(
    action: str, object_name: str | None, preposition: str | None = None, target: str | None = None
) -> str:
    """Compose a command by the grammar; a target is kept only for transfer primitives."""
    if action not in PRIMITIVES:
        raise CommandError(f"action {action!r} is not one of the ten primitives ({', '.join(PRIMITIVES)})")
    parts = [action]
    if object_name:
        parts.append(object_name)
    if action in TRANSFER_PRIMITIVES and object_name and target:
        parts += [preposition or "to", target]
    return " ".join(" ".join(parts).split())


def _split_at_preposition(tokens: list[str]) -> tuple[list[str], str | None, list[str]]:
    by_length = sorted(PREPOSITIONS, key=lambda p: -len(p.split()))
    for i in range(1, len(tokens)):
        for prep in by_length:
            words = prep.split()
            if tokens[i : i + len(words)] == words and i + len(words) < len(tokens):
                return tokens[:i], prep, tokens[i + len(words) :]
    return tokens, None, []


def parse_command(text: str) -> Command:
    """Parse free text such as ``put the red apple into a bowl`` into a canonical :class:`Command`."""
    tokens = " ".join(str(text).lower().split()).split()
    if not tokens:
        raise CommandError(f"{text!r}: empty command")
    action = tokens[0]
    if action not in PRIMITIVES:
        near = process.extractOne(action, PRIMITIVES, score_cutoff=70)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        shown = ", ".join(PRIMITIVES[:2])
        raise CommandError(f"{text!r}: action {action!r} is not one of the ten primitives ({shown}, ...){hint}")
    if len(tokens) == 1:
        raise CommandError(f"{text!r}: a command names its object after the action ({action} <object>)")
    left, preposition, right = _split_at_preposition(tokens[1:])
    object_name = normalize(" ".join(left)).name
    target = normalize(" ".join(right)).name if right else None
    if object_name is None:
        raise CommandError(f"{text!r}: no object name after the action")
    if action not in TRANSFER_PRIMITIVES:
        preposition = target = None
    return Command(action=action, object=object_name, preposition=preposition if target else None, target=target)


def _text(value: object) -> str | None:
    text = " ".join(str(value).split()) if value is not None else ""
    return text or None


def from_fields(
    action: str | None, object_text: str | None, preposition: str | None = None, target_text: str | None = None
) -> Command:
    """The command of separate fields (free text allowed), or :class:`CommandError` naming the bad field.

    Object and target are reduced to canonical names; a single-object action drops preposition and target;
    a transfer action with a target but no preposition takes :data:`DEFAULT_PREPOSITIONS`; a preposition
    without a target is dropped.

    >>> from_fields("Put", "a red apple", None, "the bowl").text
    'put apple onto bowl'
    >>> from_fields("push", "box", "onto", "plate").text
    'push box'
    >>> from_fields("put", "cup", "beside", "bowl")
    Traceback (most recent call last):
    ...
    v2c_data.commands.CommandError: preposition 'beside' is not one of into, onto, on, in, next to, ...
    """
    action_name = (_text(action) or "").lower()
    if not action_name:
        raise CommandError("a command needs an action (one of the ten primitives)", "action")
    if action_name not in PRIMITIVES:
        near = process.extractOne(action_name, PRIMITIVES, score_cutoff=70)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        message = f"action {action_name!r} is not one of the ten primitives (touch, pick, ...){hint}"
        raise CommandError(message, "action")
    object_name = normalize(_text(object_text) or "").name
    if object_name is None:
        raise CommandError(f"no object name in {object_text!r}", "object")
    target = _text(target_text) if action_name in TRANSFER_PRIMITIVES else None
    if target is None:
        return Command(action_name, object_name)
    target_name = normalize(target).name
    if target_name is None:
        raise CommandError(f"no object name in target {target_text!r}", "target")
    prep = (_text(preposition) or DEFAULT_PREPOSITIONS[action_name]).lower()
    if prep not in PREPOSITIONS:
        raise CommandError(f"preposition {prep!r} is not one of {', '.join(PREPOSITIONS[:5])}, ...", "preposition")
    return Command(action_name, object_name, prep, target_name)
