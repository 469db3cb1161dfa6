"""One command-line vocabulary: the docs' option tables are the commands' options, and the docs use no other.

docs/cli.md has one table per command; each must list exactly the options the command's parser
shows in ``--help``. Every option on a command line anywhere in README.md and docs/ must be one
the command accepts, in its current spelling. The old spellings still work, say so, and hide.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from controller_service.cli import build_parser as controller_parser
from controller_service.design import _build_parser as design_parser
from controller_service.health import build_parser as health_parser
from controller_service.ros2.controller import build_parser as ros2_parser
from wmr_cosim.cli import build_parser as cosim_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _commands() -> dict[str, argparse.ArgumentParser]:
    commands = {}

    def walk(name: str, parser: argparse.ArgumentParser) -> None:
        commands[name] = parser
        for sub_name, sub in _subparsers(parser).items():
            if sub_name != "design":
                walk(f"{name} {sub_name}", sub)

    walk("wmr-cosim", cosim_parser())
    commands.update({"wmr-cosim design": design_parser(), "wmr-controller": controller_parser(),
                     "wmr-controller --ros2": ros2_parser(), "wmr-health": health_parser()})
    return commands


COMMANDS = _commands()


def _shown(parser: argparse.ArgumentParser) -> set[str]:
    """What ``--help`` lists: option strings (no -h) and positionals, hidden ones left out."""
    names = set()
    for action in parser._actions:
        if action.help == argparse.SUPPRESS or isinstance(action, (argparse._SubParsersAction, argparse._HelpAction)):
            continue
        names.update(action.option_strings or [action.metavar or action.dest])
    return names


def _accepted(parser: argparse.ArgumentParser) -> set[str]:
    return {o for action in parser._actions for o in action.option_strings}


def _hidden(parser: argparse.ArgumentParser) -> set[str]:
    return {o for action in parser._actions if action.help == argparse.SUPPRESS for o in action.option_strings}


def _doc_tables() -> dict[str, set[str]]:
    text = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    tables: dict[str, set[str]] = {}
    for section in re.split(r"^## ", text, flags=re.M)[1:]:
        title, _, body = section.partition("\n")
        name = re.fullmatch(r"`([^`]+)`", title.strip())
        if name is None:
            continue
        cells = re.findall(r"^\| `([^`]+)` \|", body, flags=re.M)
        tables[name.group(1)] = {n.strip() for cell in cells for n in cell.split(",")}
    return tables


#: Commands with options of their own (``wmr-cosim export`` only groups its targets).
WITH_OPTIONS = sorted(name for name, parser in COMMANDS.items() if _shown(parser))


def test_docs_cli_md_has_a_table_for_every_command():
    assert set(_doc_tables()) == set(WITH_OPTIONS)


@pytest.mark.parametrize("command", WITH_OPTIONS)
def test_the_table_lists_exactly_what_the_command_shows(command):
    assert _doc_tables()[command] == _shown(COMMANDS[command])


#: A command named on a command line in the docs, and the options that follow it on that line.
_COMMAND_LINE = re.compile(r"(?:(?<![\w/-])(wmr-cosim|wmr-controller|wmr-health)|python -m (wmr_cosim|controller_service))"
                           r"((?:[ \t]+[^\s`|]+)*)")


def _command_lines(text: str):
    """(command key, [options]) for every command line in code: fenced blocks and inline spans."""
    code = re.findall(r"```.*?```", text, flags=re.S) + re.findall(r"(?<!`)`([^`\n]+)`(?!`)", text)
    code += [block for block in re.findall(r"(?:^    .*\n)+", text, flags=re.M)]   # indented blocks
    for chunk in code:
        for line in chunk.splitlines():
            for match in _COMMAND_LINE.finditer(line):
                program = match.group(1) or {"wmr_cosim": "wmr-cosim", "controller_service": "wmr-controller"}[
                    match.group(2)]
                words = match.group(3).split()
                while words and f"{program} {words[0]}" in COMMANDS:
                    program, words = f"{program} {words[0]}", words[1:]
                if program == "wmr-controller" and "--ros2" in words:
                    program, words = "wmr-controller --ros2", [w for w in words if w != "--ros2"]
                options = [w.split("=")[0].strip("[]()`,;.") for w in words if w.lstrip("[(").startswith("--")]
                yield program, [o for o in options if re.fullmatch(r"--[a-z0-9][a-z0-9-]*", o)]


def _old_spellings_table() -> str:
    text = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    return text[text.index("## Old spellings"):text.index("\n## `")]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_option_on_a_command_line_in_the_docs_exists_in_its_current_spelling(doc):
    text = doc.read_text(encoding="utf-8")
    if doc.name == "cli.md":
        text = text.replace(_old_spellings_table(), "")
    unknown, old = [], []
    for program, options in _command_lines(text):
        parser = COMMANDS[program]
        for option in options:
            if option in _hidden(parser):
                old.append(f"{program} {option}")
            elif option not in _accepted(parser):
                unknown.append(f"{program} {option}")
    assert not unknown, f"options the commands do not accept: {sorted(set(unknown))}"
    assert not old, f"deprecated spellings: {sorted(set(old))}"


def test_the_rules_find_what_they_should():
    text = "run `wmr-cosim run s.toml --out d --lock-memory` then\n\n    wmr-health --id lab --zenoh-config f\n"
    assert list(_command_lines(text)) == [("wmr-cosim run", ["--out", "--lock-memory"]),
                                          ("wmr-health", ["--id", "--zenoh-config"])]
    assert "--lock-memory" not in _accepted(COMMANDS["wmr-cosim run"])
    assert "--id" in _hidden(COMMANDS["wmr-health"])


SHARED = ("--zenoh-mode", "--zenoh-config", "--zenoh-low-latency", "--connect", "--log-level")


@pytest.mark.parametrize("command", ["wmr-cosim run", "wmr-cosim reproduce", "wmr-controller", "wmr-controller --ros2",
                                     "wmr-health"])
def test_the_shared_options_have_one_name_everywhere(command):
    shown = _shown(COMMANDS[command])
    assert set(SHARED) <= shown
    assert "--mode" not in shown or command == "wmr-cosim run"   # --mode is lockstep|realtime only
    if command != "wmr-controller --ros2":
        assert "--service-id" in shown
    if command in ("wmr-cosim run", "wmr-controller", "wmr-controller --ros2"):
        assert {"--rt-priority", "--cpu"} <= shown


def test_reproduce_offers_only_what_it_accepts():
    shown = _shown(COMMANDS["wmr-cosim reproduce"])
    assert not {o for o in shown if o.startswith("--ros2")}
    link = next(a for a in COMMANDS["wmr-cosim reproduce"]._actions if "--link" in a.option_strings)
    assert list(link.choices) == ["zenoh", "inproc"]


def test_version():
    completed = subprocess.run([sys.executable, "-m", "wmr_cosim", "--version"], capture_output=True, text=True,
                               timeout=60)
    assert completed.returncode == 0
    assert completed.stdout.strip() == f"wmr-cosim {version('wmr-cosim')}"


@pytest.mark.parametrize("old, new, value", [
    ("--id", "--service-id", "lab"), ("--timeout", "--control-timeout", "0.2"), ("--mode", "--zenoh-mode", "client"),
])
def test_an_old_spelling_works_says_it_is_deprecated_and_is_hidden(old, new, value, capsys):
    parser = health_parser()
    args = parser.parse_args([old, value])
    assert getattr(args, new.lstrip("-").replace("-", "_")) == parser.parse_args([new, value]).__dict__[
        new.lstrip("-").replace("-", "_")]
    assert f"wmr-health: {old} is deprecated and will be removed in the next release; use {new}" in \
        capsys.readouterr().err
    assert old not in parser.format_help().replace(new, "")


def test_an_old_flag_spelling_sets_the_new_flag(capsys):
    args = controller_parser().parse_args(["--low-latency"])
    assert args.zenoh_low_latency is True
    assert "--low-latency is deprecated" in capsys.readouterr().err


@pytest.mark.parametrize("level", ["info", "INFO", "Warning", "debug"])
def test_log_level_takes_any_case(level):
    for make in (controller_parser, health_parser, ros2_parser):
        assert make().parse_args(["--log-level", level]).log_level == level.upper()
    assert cosim_parser().parse_args(["reproduce", "--log-level", level]).log_level == level.upper()


def test_a_bad_log_level_names_the_choices(capsys):
    with pytest.raises(SystemExit):
        health_parser().parse_args(["--log-level", "loud"])
    assert "--log-level: got 'loud', expected one of DEBUG, INFO, WARNING, ERROR (any case)" in capsys.readouterr().err
