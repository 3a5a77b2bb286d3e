
from service.cli import build_parser, main
from tests._helpers import cli


def test_help_lists_commands(capsys):
    parser = build_parser()
    text = parser.format_help()
    assert "COMMAND" in text


def test_unknown_command_exits_2():
    proc = cli("no-such-command")
    assert proc.returncode == 2
    assert "invalid choice" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_main_requires_a_command(capsys):
    try:
        main([])
    except SystemExit as exc:
        assert exc.code == 2
    else:  # pragma: no cover
        raise AssertionError("expected argparse to exit")


def test_help_texts_carry_no_rest_markup():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, command in sub.choices.items():
        text = command.format_help()
        assert "``" not in text, name
        assert ":mod:`" not in text and ":class:`" not in text, name
