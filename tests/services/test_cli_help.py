"""Every `carpush` subcommand's --help: plain text, every option explained, defaults shown."""

from __future__ import annotations

import argparse
import importlib

import pytest

from services.cli import SUBCOMMANDS


class _Captured(Exception):
    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.parser = parser


def _parser_of(name: str, monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    module, func, _ = SUBCOMMANDS[name]

    def capture(self: argparse.ArgumentParser, *a: object, **k: object) -> None:
        raise _Captured(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    try:
        getattr(importlib.import_module(module), func)([])
    except _Captured as c:
        return c.parser
    raise AssertionError(f"carpush {name} did not parse its arguments")


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_help_is_plain_text_with_every_option_explained(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    parser = _parser_of(name, monkeypatch)
    text = parser.format_help()
    for markup in ("``", ":class:", ":func:", ":data:", "../shared"):
        assert markup not in text, f"carpush {name} --help shows {markup!r}"
    unexplained = [
        a.option_strings or [a.dest]
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction) and not a.help
    ]
    assert unexplained == [], f"carpush {name}: options without help: {unexplained}"
    has_default = any(
        a.default not in (None, False, argparse.SUPPRESS) and a.help != argparse.SUPPRESS
        for a in parser._actions
        if a.option_strings
    )
    if has_default:
        assert "(default:" in text, f"carpush {name} --help shows no defaults"
