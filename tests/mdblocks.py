"""The fenced code blocks of Markdown files, for tests/test_docs.py (which runs them).

A block is a fence of three or more backticks with an info string (```sh, ```python);
fences without one (```) are listings, never run. An HTML comment on the line(s) just
before a fence annotates it:

- ``<!-- not-run: reason -->``: the block is not run (a reason is required);
- ``<!-- not-run "TEXT" "OTHER": reason -->``: in a sh block, the lines containing
  TEXT or OTHER are not run (the rest are);
- ``<!-- slow -->``: the block is run with the tiny settings test_docs.py states;
- ``<!-- tiny: "TEXT" -> "OTHER" -->``: the test runs the block with TEXT replaced by
  OTHER (fewer epochs, say), each pair written out in the Markdown source.

A python block with ``if __name__ == "__main__":`` is run as a script in a process of
its own (as a user saving it would run it); the others of a file run in order in one
namespace, as one session would.

Blank lines and comments may not separate an annotation from its fence.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

RUNNABLE = ("sh", "bash", "console", "python", "py")
_FENCE = re.compile(r"^(?P<indent>\s*)(?P<ticks>`{3,})(?P<info>[^`]*)$")
_NOTE = re.compile(r"^\s*<!--\s*(?P<body>.*?)\s*-->\s*$")
_NOT_RUN = re.compile(r'^not-run(?P<lines>(?:\s+"[^"]+")*)\s*:\s*(?P<reason>\S.*)$')


class MarkdownError(ValueError):
    """A Markdown file's blocks cannot be read: names the file and line."""


@dataclasses.dataclass
class Block:
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str  # the info string's first word, lower case ("" for a listing)
    code: str
    not_run: str | None = None  # the reason, when the whole block is not run
    skip_lines: tuple[str, ...] = ()  # sh lines containing one of these are not run
    skip_reason: str | None = None
    slow: bool = False
    tiny: tuple[tuple[str, str], ...] = ()  # (text, replacement) for the test run

    @property
    def script(self) -> bool:
        return self.kind == "python" and re.search(r"^if __name__ == .__main__.:", self.code, re.M) is not None

    @property
    def test_code(self) -> str:
        code = self.code
        for a, b in self.tiny:
            code = code.replace(a, b)
        return code

    @property
    def runnable(self) -> bool:
        return self.lang in RUNNABLE and self.not_run is None

    @property
    def kind(self) -> str:
        return "python" if self.lang in ("python", "py") else "sh" if self.lang in RUNNABLE else "text"

    @property
    def where(self) -> str:
        return f"{self.path.name}:{self.line}"


def blocks(path: str | Path) -> list[Block]:
    """Every fenced block of a Markdown file, in order, with its annotations."""
    path = Path(path)
    lines = path.read_text(encoding="utf-8").splitlines()
    out: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        ticks, info = m.group("ticks"), m.group("info").strip()
        close = re.compile(r"^\s*" + ticks + r"`*\s*$")
        j = i + 1
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        if j == len(lines):
            raise MarkdownError(f"{path}:{i + 1}: a fence that is never closed")
        indent = len(m.group("indent"))
        code = "\n".join(line[indent:] if line[:indent].strip() == "" else line for line in lines[i + 1 : j])
        b = Block(path, i + 1, info.split()[0].lower() if info else "", code + "\n")
        k = i - 1
        while k >= 0 and (n := _NOTE.match(lines[k])):
            body = n.group("body")
            if body == "slow":
                b.slow = True
            elif body.startswith("tiny:"):
                pairs = re.findall(r'"([^"]*)"\s*->\s*"([^"]*)"', body)
                if not pairs:
                    raise MarkdownError(f'{path}:{k + 1}: a tiny note is <!-- tiny: "TEXT" -> "OTHER" -->')
                b.tiny += tuple(pairs)
            elif body.startswith("not-run"):
                nr = _NOT_RUN.match(body)
                if not nr:
                    raise MarkdownError(f'{path}:{k + 1}: a not-run note needs a reason: <!-- not-run: why --> or <!-- not-run "TEXT": why -->')
                if nr.group("lines"):
                    b.skip_lines = tuple(re.findall(r'"([^"]+)"', nr.group("lines")))
                    b.skip_reason = nr.group("reason")
                else:
                    b.not_run = nr.group("reason")
            k -= 1
        for a, _ in b.tiny:
            if a not in b.code:
                raise MarkdownError(f"{path}:{b.line}: its tiny note replaces {a!r}, which the block does not have")
        if b.skip_lines:
            missing = [s for s in b.skip_lines if s not in b.code]
            if missing:
                raise MarkdownError(f"{path}:{b.line}: its not-run note names {missing}, which no line of the block has")
        out.append(b)
        i = j + 1
    return out


def sh_commands(block: Block) -> list[str]:
    """The commands of a sh block: one per line (a trailing backslash continues it),
    comments dropped, `[...]` optional parts dropped (the synopsis' minimal form), the
    lines of a not-run note left out."""
    cmds: list[str] = []
    cur = ""
    for raw in block.test_code.splitlines():
        line = raw.rstrip()
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        cur += line
        cmd, cur = cur, ""
        if any(s in cmd for s in block.skip_lines):
            continue
        cmd = _strip_comment(cmd)
        prev = None
        while prev != cmd:  # nested brackets: the innermost first
            prev, cmd = cmd, re.sub(r"\s*\[[^\[\]]*\]", "", cmd)
        cmd = " ".join(cmd.split())
        if cmd:
            cmds.append(cmd)
    return cmds


def _strip_comment(line: str) -> str:
    """`line` without its `# ...` comment (a # outside quotes, after a blank or at the start)."""
    quote = None
    for i, c in enumerate(line):
        if quote:
            if c == quote:
                quote = None
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i]
    return line
