import pytest

from v2c_data.commands import CommandError, parse_command, render_command


@pytest.mark.parametrize(
    ("parts", "command"),
    [
        pytest.param(("put", "apple", "into", "bowl"), "put apple into bowl", id="transfer-with-target"),
        pytest.param(("pour", "bottle", "into", "cup"), "pour bottle into cup", id="pour"),
        pytest.param(("move", "cup", None, None), "move cup", id="transfer-without-target"),
        pytest.param(("pick", "spoon", "from", "table"), "pick spoon", id="single-object-drops-target"),
        pytest.param(("push", "block", None, None), "push block", id="push"),
        pytest.param(("put", "pressure cooker", "next to", "pot"), "put pressure cooker next to pot", id="multiword"),
    ],
)
def test_render_command(parts, command):
    assert render_command(*parts) == command


def test_render_rejects_unknown_action():
    with pytest.raises(CommandError, match="'throw' is not one of the ten primitives"):
        render_command("throw", "ball")


@pytest.mark.parametrize(
    ("text", "command"),
    [
        ("put apple into bowl", "put apple into bowl"),
        ("Put the red apple into a bowl", "put apple into bowl"),
        ("pour water bottle into mug", "pour bottle into cup"),
        ("move   the cup  away from the kettle", "move cup away from kettle"),
        ("pick spoons", "pick spoon"),
        ("drop egg into pan", "drop egg"),
        ("put a box of tissues in front of laptop", "put box in front of laptop"),
    ],
)
def test_parse_command_round_trips_to_canonical(text, command):
    assert parse_command(text).text == command


@pytest.mark.parametrize(
    ("text", "message"),
    [("", "empty command"), ("pick", "names its object"), ("pik cup", "did you mean 'pick'"), ("put the", "no object")],
)
def test_parse_command_errors_name_the_problem(text, message):
    with pytest.raises(CommandError, match=message):
        parse_command(text)
