"""docs/reference/cli.md, the command line's reference, generated from e2t's argparse parser.

    .venv/bin/python bench/tools/cli_doc.py            # rewrite docs/reference/cli.md
    .venv/bin/python bench/tools/cli_doc.py --check    # exit 1 (and say what differs) when it is stale

tests/test_docs.py runs the check, so a flag added without regenerating fails CI.
"""

from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "reference" / "cli.md"

HEADER = """# The command line

Every command and flag of `e2t`, generated from its parser by `bench/tools/cli_doc.py`
(`--check` says whether this page is current; the docs test runs it). `e2t COMMAND
--help` prints the same. What the commands are for: [the source](../source-format.md)
(synth, inspect), [the store](../store.md) (convert, validate, info),
[training](../models.md) (train, evaluate, benchmark), [streaming](../stream.md)
(stream, export), [pictures](../pictures.md) (plot, render), [the joint
map](../joint-map.md) (calibrate-joints).
"""


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _name(action: argparse.Action) -> str:
    if action.option_strings:
        flags = ", ".join(f"`{s}`" for s in action.option_strings)
        if action.nargs == 0:
            return flags
        metavar = action.metavar or (action.dest.upper() if action.choices is None else "{" + ",".join(map(str, action.choices)) + "}")
        if isinstance(metavar, tuple):
            metavar = " ".join(metavar)
        value = f"[{metavar}]" if action.nargs == "?" else f"{metavar} ..." if action.nargs in ("*", "+") else metavar
        return f"{flags} `{value}`"
    metavar = action.metavar or action.dest
    return f"`{metavar}`" + (" (optional)" if action.nargs == "?" else " ..." if action.nargs in ("*", "+") else "")


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS) or (action.required and action.option_strings):
        return "required" if action.required and action.option_strings else ""
    return f"`{action.default}`"


def _help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    text = parser._get_formatter()._expand_help(action) if action.help else ""
    if action.choices is not None and not action.option_strings:
        text = (text + " " if text else "") + "one of: " + ", ".join(map(str, action.choices))
    elif action.choices is not None and action.metavar is not None:
        text = (text + "; " if text else "") + "one of: " + ", ".join(map(str, action.choices))
    return _cell(text)


def _table(parser: argparse.ArgumentParser, actions) -> list[str]:
    rows = ["| argument | default | meaning |", "|---|---|---|"]
    for a in actions:
        if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) or a.help == argparse.SUPPRESS:
            continue
        rows.append(f"| {_name(a)} | {_default(a)} | {_help(parser, a)} |")
    return rows if len(rows) > 2 else []


def _section(title: str, parser: argparse.ArgumentParser, help_text: str | None) -> list[str]:
    out = [f"## {title}", ""]
    usage = " ".join(parser.format_usage().split())
    out += ["```text", usage.removeprefix("usage: "), "```", ""]
    about = parser.description or help_text
    if about:
        out += [_cell(about), ""]
    plain = ("positional arguments", "options", "optional arguments")
    groups = [(None, [a for g in parser._action_groups if g.title in plain for a in g._group_actions])]
    groups += [(g, g._group_actions) for g in parser._action_groups if g.title not in plain]
    for group, actions in groups:
        rows = _table(parser, actions)
        if not rows:
            continue
        if group is not None:
            out += [f"*{_cell(group.title)}*" + (f": {_cell(group.description)}" if group.description else ""), ""]
        out += rows + [""]
    return out


def markdown(parser: argparse.ArgumentParser | None = None) -> str:
    if parser is None:
        from e2t.cli import build_parser

        parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    lines = HEADER.splitlines() + [""]
    lines += ["| command | what it does |", "|---|---|"]
    lines += [f"| [`e2t {name}`](#e2t-{name}) | {_cell(helps.get(name) or '')} |" for name in sub.choices]
    lines += ["", "`e2t --version` prints the version.", ""]
    for name, p in sub.choices.items():
        lines += _section(f"e2t {name}", p, helps.get(name))
    return "\n".join(lines).rstrip() + "\n"


def stale(path: Path = DOC) -> str | None:
    """None when `path` is what the parser gives, else a unified diff."""
    want = markdown()
    have = path.read_text(encoding="utf-8") if path.is_file() else ""
    if have == want:
        return None
    return "".join(difflib.unified_diff(have.splitlines(True), want.splitlines(True), str(path), "generated", n=1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 when stale")
    ap.add_argument("--out", type=Path, default=DOC)
    args = ap.parse_args(argv)
    if args.check:
        diff = stale(args.out)
        if diff:
            print(f"{args.out} is stale; regenerate it: .venv/bin/python bench/tools/cli_doc.py\n{diff}")
            return 1
        print(f"{args.out} is current")
        return 0
    args.out.write_text(markdown(), encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
