import json

import pytest
from click.testing import CliRunner

from v2c_data.cli import cli
from v2c_data.objects import clip_object_set, load_vocabulary, normalize, vocabulary


@pytest.mark.parametrize(
    ("text", "name", "object_set"),
    [
        pytest.param("pen", "pen", "other", id="plain"),
        pytest.param("a pen", "pen", "other", id="article"),
        pytest.param("pens", "pen", "other", id="plural"),
        pytest.param("Knives", "knife", "standard", id="irregular-plural"),
        pytest.param("strawberries", "strawberry", "novel", id="plural-ies"),
        pytest.param("water bottle", "bottle", "standard", id="compound-head"),
        pytest.param("bottle cap", "cap", "other", id="compound-not-bottle"),
        pytest.param("orange cup", "cup", "standard", id="colour-that-is-a-fruit"),
        pytest.param("orange", "orange", "standard", id="the-fruit"),
        pytest.param("a box of tissues", "box", "standard", id="x-of-y"),
        pytest.param("a piece of paper", "paper", "other", id="measure-of-y"),
        pytest.param("bunch of grapes", "grape", "novel", id="measure-of-novel"),
        pytest.param("a glas bottle", "bottle", "standard", id="typo-adjective"),
        pytest.param("botle", "bottle", "standard", id="typo-head"),
        pytest.param("Lemmon", "lemon", "novel", id="typo-novel"),
        pytest.param("botlle", "bottle", "standard", id="typo-transposition"),
        pytest.param("soy sauce", "sauce", "other", id="real-word-is-not-a-typo-of-saucer"),
        pytest.param("a tablet", "tablet", "other", id="real-word-is-not-a-typo-of-table"),
        pytest.param("jbl speaker", "speaker", "other", id="real-word-is-not-a-typo-of-sneaker"),
        pytest.param("a spool of thread", "spool", "other", id="short-word-one-edit-is-not-a-typo"),
        pytest.param("pressure-cooker", "pressure cooker", "novel", id="hyphenated-category"),
        pytest.param("orange post-it", "post-it", "other", id="hyphenated-unknown"),
        pytest.param('"plastic chair', "chair", "other", id="junk-quote"),
        pytest.param("shoe\x7f", "shoe", "other", id="junk-del"),
        pytest.param("cup.", "cup", "standard", id="trailing-period"),
        pytest.param("two red chillies", "chili", "novel", id="quantity-colour-plural"),
        pytest.param("red pressure cooker", "pressure cooker", "novel", id="multiword-category"),
        pytest.param("a cup with water", "cup", "standard", id="trailing-modifier"),
        pytest.param("mug", "cup", "standard", id="alias"),
        pytest.param("remote control", "remote", "other", id="other-alias"),
        pytest.param("fidget spinner", "spinner", "other", id="unknown-head-noun"),
        pytest.param("cup holder", "holder", "other", id="compound-holder"),
        pytest.param("the", None, "other", id="nothing-left"),
        pytest.param("", None, "other", id="empty"),
    ],
)
def test_normalize(text, name, object_set):
    result = normalize(text)
    assert (result.text, result.name, result.set) == (text, name, object_set)


def test_short_words_are_not_fuzzed_into_categories():
    # "pan" is a standard category; "pen" (and "cap" vs "cup") must stay themselves.
    assert normalize("pen").name == "pen"
    assert normalize("cap").name == "cap"


def test_vocabulary_sets_match_the_paper():
    vocab = vocabulary()
    assert vocab.names_in("standard") == sorted(
        ["apple", "pan", "bottle", "orange", "kettle", "egg", "plate", "box", "spoon", "spatula", "knife", "cup"]
    )
    assert vocab.names_in("novel") == sorted(
        ["carrot", "block", "grape", "chili", "banana", "lemon", "pot", "strawberry", "pressure cooker"]
    )


def test_alias_naming_two_categories_is_an_error(tmp_path):
    path = tmp_path / "objects.yaml"
    path.write_text("standard:\n  cup: [mug]\nnovel:\n  pot: [mug]\n")
    with pytest.raises(ValueError, match="alias 'mug' names both 'cup' and 'pot'"):
        load_vocabulary(path)


@pytest.mark.parametrize(
    ("obj", "target", "expected"),
    [("apple", "bowl", "standard"), ("apple", "lemon", "novel"), ("pen", "cup", "other"), ("carrot", None, "novel")],
)
def test_clip_object_set(obj, target, expected):
    assert clip_object_set(obj, target) == expected


def test_cli_normalize_json_keeps_input_order(tmp_path):
    listing = tmp_path / "texts.txt"
    listing.write_text("a box of tissues\r\nbananas\n")
    result = CliRunner().invoke(cli, ["objects", "normalize", "water bottle", "--file", str(listing), "--json"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.output.splitlines()]
    assert rows == [
        {"text": "water bottle", "name": "bottle", "set": "standard"},
        {"text": "a box of tissues", "name": "box", "set": "standard"},
        {"text": "bananas", "name": "banana", "set": "novel"},
    ]
    assert all(list(row) == ["text", "name", "set"] for row in rows)


def test_cli_normalize_reads_stdin():
    result = CliRunner().invoke(cli, ["objects", "normalize", "--file", "-"], input="knives\n")
    assert result.exit_code == 0
    assert result.output == "knives\tknife\tstandard\n"


def test_cli_normalize_without_input_is_a_usage_error():
    result = CliRunner().invoke(cli, ["objects", "normalize"])
    assert result.exit_code == 2
