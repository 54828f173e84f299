"""Object names: free text typed by crowd workers or reviewers -> a canonical category and its set.

SSv2 placeholders are free text: ``pen``, ``a pen``, ``pens``, ``\\"plastic chair``, ``a glas bottle``,
``orange cup``, ``a box of tissues``. Commands need one canonical name per thing, and the paper's splits
need to know whether it is one of the 12 standard or 9 novel categories (``annotations/objects.yaml``).

The rule, in order: clean (lower case, control characters and punctuation dropped), drop leading
articles and quantities, ``X of Y`` -> X (or Y when X is a measure such as ``piece`` or ``pair``), cut
trailing modifiers (``cup with water`` -> cup), lemmatise the head noun (lemminflect: ``knives`` ->
knife), then match the longest suffix against the categories and their aliases (so ``water bottle`` is a
bottle and ``bottle cap`` a cap), then a fuzzy match of the head noun for typos (rapidfuzz; only for heads
that are no English noun, so ``sauce`` is not taken for ``saucer``), else the cleaned head noun itself in
set ``other``. Results are cached per unique string.

>>> normalize("a box of tissues")
ObjectName(text='a box of tissues', name='box', set='standard')
>>> [normalize(t).name for t in ["water bottle", "bottle cap", "orange cup", "Knives", "a glas bottle"]]
['bottle', 'cap', 'cup', 'knife', 'bottle']
>>> normalize("two red chillies").set
'novel'
"""

from __future__ import annotations

import functools
import re
import unicodedata
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from v2c_data.errors import V2CError

# yaml, lemminflect and rapidfuzz are imported where they are used (~0.1-0.2 s): a module that only needs
# OTHER_SET (ingest's unlabelled rows) does not pay for the grammar.

OBJECTS_YAML = Path(str(resources.files("v2c_data") / "annotations" / "objects.yaml"))
OTHER_SET = "other"
"""The set of a name outside the categories, and of a clip with neither object nor target named
(``clip_object_set(None, None)``, an unlabelled clip's)."""

DETERMINERS = frozenset(
    "a an the some any my your his her its our their this that these those another each every "
    "one two three four five six seven eight nine ten few several many lots".split()
)
MEASURES = frozenset(
    "piece pieces pair pairs bunch bunches handful lot lots couple set sets stack stacks pile piles bit bits "
    "sheet sheets slice slices roll rolls bundle bundles group groups heap".split()
)
MODIFIER_WORDS = frozenset(
    "with on in from for that which full filled containing inside under near without at into onto to by "
    "made over behind beside".split()
)
FUZZY_MIN_SCORE = 88  # rapidfuzz ratio 0-100; lower catches more typos but also maps real words wrongly
FUZZY_MIN_LENGTH = 4  # shorter words (pen/pan, cap/cup) are too close to fuzz safely
FUZZY_EDIT_MIN_LENGTH = 6  # from 6 letters one edit or transposition is a typo (not at 5: spool/spoon)

_NOT_WORD = re.compile(r"[^\w'\- ]+|_")  # letters of any script


@dataclass(frozen=True)
class ObjectName:
    """One normalised object name: the input ``text``, canonical ``name`` (None if nothing is left) and ``set``."""

    text: str
    name: str | None
    set: str


@dataclass(frozen=True)
class Vocabulary:
    """The categories of ``objects.yaml``: alias/name -> canonical name, and canonical name -> set."""

    aliases: dict[str, str]
    sets: dict[str, str]
    version: int

    @property
    def names(self) -> list[str]:
        return sorted(self.sets)

    def names_in(self, object_set: str) -> list[str]:
        return sorted(n for n, s in self.sets.items() if s == object_set)


class VocabularyError(V2CError, ValueError):
    """A categories file that cannot be read or contradicts itself."""


def load_vocabulary(path: str | Path = OBJECTS_YAML) -> Vocabulary:
    """Read a categories file (same shape as ``annotations/objects.yaml``)."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise VocabularyError(f"{path}: not a readable categories file ({' '.join(str(err).split())})") from err
    if not isinstance(data, dict):
        raise VocabularyError(f"{path}: expected a mapping of standard / novel / other categories")
    aliases: dict[str, str] = {}
    sets: dict[str, str] = {}
    for object_set in ("standard", "novel", "other"):
        for name, names in (data.get(object_set) or {}).items():
            if name in sets:
                raise VocabularyError(f"{path}: category {name!r} is listed twice ({sets[name]} and {object_set})")
            sets[name] = object_set
            for alias in [name, *(names or [])]:
                key = _clean(alias)
                if aliases.get(key, name) != name:
                    raise VocabularyError(f"{path}: alias {alias!r} names both {aliases[key]!r} and {name!r}")
                aliases[key] = name
    return Vocabulary(aliases=aliases, sets=sets, version=int(data.get("version", 1)))


@functools.cache
def vocabulary() -> Vocabulary:
    """The shipped vocabulary, loaded once."""
    return load_vocabulary()


def _clean(text: str) -> str:
    text = _NOT_WORD.sub(" ", unicodedata.normalize("NFKC", text).lower())
    tokens = [tok.strip("'-") for tok in text.split()]
    return " ".join(tok for tok in tokens if tok)


IRREGULAR_PLURALS = frozenset("mice men women children feet teeth geese people dice lice oxen".split())


@functools.lru_cache(maxsize=50_000)
def _lemma(word: str) -> str:
    """Singular of a head noun (lemminflect), preferring a known category when there are several."""
    known = vocabulary().aliases
    if word in known or not (word.endswith("s") or word in IRREGULAR_PLURALS):
        return word
    from lemminflect import getLemma

    lemmas = getLemma(word, upos="NOUN")
    if not lemmas or word in lemmas:
        return word
    return next((lem for lem in lemmas if lem in known), lemmas[0])


@functools.lru_cache(maxsize=50_000)
def _fuzzy(head: str) -> str | None:
    """The category whose name or alias is within typo distance of ``head``, if ``head`` is no English noun."""
    from lemminflect import getLemma
    from rapidfuzz import fuzz, process
    from rapidfuzz.distance import DamerauLevenshtein

    if len(head) < FUZZY_MIN_LENGTH:
        return None
    aliases = vocabulary().aliases
    match = process.extractOne(head, aliases.keys(), scorer=fuzz.ratio, score_cutoff=FUZZY_MIN_SCORE)
    if match is None and len(head) >= FUZZY_EDIT_MIN_LENGTH:  # one edit or swap: "botlle", "bottel"
        match = process.extractOne(head, aliases.keys(), scorer=DamerauLevenshtein.distance, score_cutoff=1)
    if not match or match[0][0] != head[0]:
        return None
    # a real English noun (speaker, cooler, market) is not a typo of a category; asked last, as lemminflect's
    # dictionary takes ~0.5 s to load and most heads near no category need no answer from it
    return None if getLemma(head, upos="NOUN", lemmatize_oov=False) else aliases[match[0]]


def _head_phrase(tokens: list[str]) -> list[str]:
    """Drop determiners, resolve ``X of Y`` and cut trailing modifiers; return what names the thing."""
    while tokens and (tokens[0] in DETERMINERS or tokens[0].isdigit()):
        tokens = tokens[1:]
    if "of" in tokens:
        i = tokens.index("of")
        left, right = tokens[:i], tokens[i + 1 :]
        tokens = _head_phrase(right) if (not left or left[-1] in MEASURES) else left
    for i, tok in enumerate(tokens):
        if tok in MODIFIER_WORDS and i > 0:
            return tokens[:i]
    return tokens


@functools.lru_cache(maxsize=200_000)
def _normalize_cached(text: str) -> tuple[str | None, str]:
    vocab = vocabulary()
    tokens = _head_phrase(_clean(text).split())
    if not tokens:
        return None, OTHER_SET
    head = _lemma(tokens[-1])
    tokens = [*tokens[:-1], head]
    for k in range(len(tokens), 0, -1):
        phrase = " ".join(tokens[-k:])
        name = vocab.aliases.get(phrase) or vocab.aliases.get(phrase.replace("-", " "))  # frying-pan
        if name:
            return name, vocab.sets[name]
    name = _fuzzy(head)
    return (name, vocab.sets[name]) if name else (head, OTHER_SET)


def normalize(text: str) -> ObjectName:
    """Canonical name and set of free-text ``text`` (cached per unique string)."""
    name, object_set = _normalize_cached(text)
    return ObjectName(text=text, name=name, set=object_set)


def object_set_of(name: str | None) -> str:
    """The set (standard | novel | other) of a canonical name; unknown names are ``other``."""
    return vocabulary().sets.get(name, OTHER_SET) if name else OTHER_SET


def clip_object_set(object_name: str | None, target_name: str | None) -> str:
    """A clip's set: ``novel`` if object or target is novel, ``standard`` if the object is standard, else ``other``."""
    sets = (object_set_of(object_name), object_set_of(target_name))
    if "novel" in sets:
        return "novel"
    return "standard" if sets[0] == "standard" else OTHER_SET
