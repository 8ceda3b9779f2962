"""The documentation cannot rot: every Python block of the README and ``docs/`` runs, and
every ``wsl-gym`` command of their shell blocks parses with the real CLI parser.

A page's Python blocks run in order in one namespace (a page reads as one session), in a
temp folder, with ``WSL_GYM_HOME`` holding the prepared ``tiny`` preset. An HTML comment on
the line before a block changes how it runs:

- ``<!-- docs-test: replace "large-shift" "tiny" "200_000" "256" -->``: literal
  substitutions (``"old" "new"`` pairs) applied before it runs, for blocks that show a
  setting that takes hours;
- ``<!-- docs-test: skip -->``: not run (a block that cannot run here, the page says why).
"""

from __future__ import annotations

import re
import shlex
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import pytest

from wsl_gym.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
FENCE = re.compile(r"^(?P<indent> *)```(?P<lang>[\w-]*)[^\n]*\n(?P<body>.*?)^(?P=indent)```",
                   re.M | re.S)
MARKER = re.compile(r"<!--\s*docs-test:\s*(?P<verb>skip|replace)(?P<args>.*?)-->\s*$")
SHELL = {"bash", "sh", "shell", "console"}
CLI_PREFIX = re.compile(r"^(?:\$\s*)?(?:[A-Z_][A-Z0-9_]*=\S*\s+)*(?:\S*/)?wsl-gym(?:\s|$)")


@dataclass(frozen=True)
class Block:
    """One fenced block of a page: its language, source, first line and marker."""

    page: Path
    lang: str
    source: str
    line: int
    marker: tuple[str, tuple[str, ...]] | None

    def code(self) -> str:
        """The source with the marker's substitutions applied."""
        source = self.source
        if self.marker and self.marker[0] == "replace":
            pairs = self.marker[1]
            if len(pairs) % 2:
                raise ValueError(f"{self.where}: docs-test replace needs old/new pairs")
            for old, new in zip(pairs[::2], pairs[1::2], strict=True):
                if old not in source:
                    raise ValueError(f"{self.where}: docs-test replace {old!r} not in block")
                source = source.replace(old, new)
        return source

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def blocks(page: Path) -> list[Block]:
    """The fenced blocks of a Markdown page, with the marker comment before each."""
    text = page.read_text()
    found = []
    for match in FENCE.finditer(text):
        line = text.count("\n", 0, match.start()) + 1
        before = text[:match.start()].rstrip("\n").rsplit("\n", 1)[-1]
        marker = MARKER.search(before)
        found.append(Block(
            page, match["lang"].lower(), _dedent(match["body"], len(match["indent"])), line,
            (marker["verb"], tuple(shlex.split(marker["args"]))) if marker else None))
    return found


def _dedent(body: str, indent: int) -> str:
    return "\n".join(line[indent:] for line in body.split("\n"))


def _pages_with(langs: set[str]) -> list[Path]:
    return [page for page in PAGES if any(b.lang in langs for b in blocks(page))]


def cli_commands(block: Block) -> list[tuple[int, list[str]]]:
    """The ``wsl-gym`` command lines of a shell block (continuations joined, comments and
    environment assignments dropped): (line number, argv after ``wsl-gym``)."""
    commands, pending, start = [], "", 0
    for offset, raw in enumerate(block.source.split("\n")):
        if not pending:
            start = block.line + 1 + offset
        pending += raw.rstrip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        line, pending = pending.strip(), ""
        for part in re.split(r"\s*(?:&&|\|\||;)\s*", line):
            if CLI_PREFIX.match(part):
                argv = shlex.split(part, comments=True)
                while argv and not argv[0].endswith("wsl-gym"):
                    argv.pop(0)
                commands.append((start, argv[1:]))
    return commands


@pytest.fixture(scope="module")
def docs_home(tiny_features, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ``WSL_GYM_HOME`` whose ``tiny`` preset is the session's prepared one (a link: the
    seed detectors other tests fitted there are reused, not fitted again)."""
    scenario, _ = tiny_features
    home = tmp_path_factory.mktemp("docs_home")
    (home / "scenarios").mkdir()
    (home / "scenarios" / "tiny").symlink_to(scenario.root, target_is_directory=True)
    return home


@pytest.mark.parametrize("page", _pages_with({"python"}),
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_python_blocks_run(page: Path, docs_home: Path, tmp_path: Path,
                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WSL_GYM_HOME", str(docs_home))
    monkeypatch.setenv("CI", "true")
    monkeypatch.chdir(tmp_path)
    # a module of its own, as a user's script or test module is: pickle finds its classes
    module = types.ModuleType("docs_" + re.sub(r"\W", "_", str(page.relative_to(ROOT))))
    monkeypatch.setitem(sys.modules, module.__name__, module)
    namespace = module.__dict__
    for block in blocks(page):
        if block.lang != "python" or (block.marker and block.marker[0] == "skip"):
            continue
        try:
            exec(compile(block.code(), block.where, "exec"), namespace)  # noqa: S102
        except Exception as error:
            raise AssertionError(f"the block at {block.where} fails: {error!r}") from error


@pytest.mark.parametrize("page", _pages_with(SHELL), ids=lambda p: str(p.relative_to(ROOT)))
def test_cli_commands_parse(page: Path) -> None:
    parser = build_parser()
    for block in blocks(page):
        if block.lang not in SHELL:
            continue
        for line, argv in cli_commands(block):
            try:
                parser.parse_args(argv)
            except SystemExit as exit_:
                if exit_.code:  # --help exits 0
                    raise AssertionError(f"{block.page.relative_to(ROOT)}:{line}: "
                                         f"`wsl-gym {shlex.join(argv)}` does not parse") from None


def test_collector_finds_blocks_and_markers(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "text\n\n<!-- docs-test: replace \"large-shift\" \"tiny\" -->\n```python\n"
        "x = 'large-shift'\n```\n\n```bash\nCI=true wsl-gym benchmark --trials 1 \\\n"
        "    --budgets 5   # a comment\nmake demo && .venv/bin/wsl-gym zoo\n```\n"
        "<!-- docs-test: skip -->\n```python\nraise SystemExit\n```\n")
    found = blocks(page)
    assert [b.lang for b in found] == ["python", "bash", "python"]
    assert found[0].code() == "x = 'tiny'\n" and found[0].line == 4
    assert found[2].marker == ("skip", ())
    assert cli_commands(found[1]) == [(9, ["benchmark", "--trials", "1", "--budgets", "5"]),
                                      (11, ["zoo"])]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["benchmark", "--no-such-flag"])
