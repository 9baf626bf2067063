"""The README is a user's guide, and the docs hold together (issue 24, part 4).

Fast and in-process: these tests read Markdown files and nothing else.

* README.md is at most 250 lines, names no machine or CPU and cites no commit
  (dated measurements live in docs/benchmarks.md, history in CHANGELOG.md);
* every relative link in README.md, CHANGELOG.md and docs/*.md resolves to a
  file or folder of the repository;
* no paragraph of those files runs over 15 lines (a long one wants bullets).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
MAX_README_LINES = 250
MAX_PARAGRAPH_LINES = 15

MACHINE = re.compile(r"\b(Xeon|EPYC|AMD|Zen ?4|AMX|Intel|H100|H200)\b", re.IGNORECASE)
# A commit as git abbreviates it: 7 to 40 hex digits with at least one digit and one
# letter a-f. A hex colour (#ff8800) is not one: a '#' before the word excludes it.
HEX_WORD = re.compile(r"(?<![#\w])[0-9a-fA-F]{7,40}(?!\w)")
# [text](target) and ![alt](target); the target ends at whitespace or ')'.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def doc_files() -> list[Path]:
    files = [README, REPO / "CHANGELOG.md", *sorted((REPO / "docs").glob("*.md"))]
    return [f for f in files if f.exists()]


def is_commit_hash(word: str) -> bool:
    return bool(re.search(r"[0-9]", word)) and bool(re.search(r"[a-fA-F]", word))


def strip_code_blocks(text: str) -> str:
    """The text with fenced code blocks blanked (line numbers kept)."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith(("```", "~~~")):
            fenced = not fenced
            out.append("")
            continue
        out.append("" if fenced else line)
    return "\n".join(out)


def relative_links(text: str) -> list[str]:
    targets = []
    for target in LINK.findall(strip_code_blocks(text)):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue  # http(s)://, mailto:, or an anchor in the same file
        targets.append(target.split("#", 1)[0])
    return targets


def long_paragraphs(text: str) -> list[tuple[int, int]]:
    """(first line number, length) of each paragraph over MAX_PARAGRAPH_LINES.

    A paragraph is a run of lines that are none of: blank, a table row, a list
    item (nor its indented continuation), a heading, or inside a code fence.
    """
    found: list[tuple[int, int]] = []
    start, length, fenced, in_list = 0, 0, False, False

    def close() -> None:
        if length > MAX_PARAGRAPH_LINES:
            found.append((start, length))

    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith(("```", "~~~")):
            fenced = not fenced
            close()
            length = 0
            continue
        list_item = bool(re.match(r"^\s*([-*+]|\d+[.)])\s", line))
        if list_item:
            in_list = True
        elif not stripped:
            in_list = False
        continuation = in_list and line.startswith((" ", "\t"))
        if fenced or not stripped or stripped.startswith(("|", "#")) or list_item or continuation:
            close()
            length = 0
            continue
        if length == 0:
            start = number
        in_list = False
        length += 1
    close()
    return found


def test_the_readme_is_at_most_250_lines() -> None:
    n_lines = len(README.read_text(encoding="utf-8").splitlines())
    assert n_lines <= MAX_README_LINES, f"README.md has {n_lines} lines; move detail to docs/"


def test_the_readme_names_no_machine() -> None:
    hits = [
        f"line {n}: {m.group(0)}"
        for n, line in enumerate(README.read_text(encoding="utf-8").splitlines(), start=1)
        for m in MACHINE.finditer(line)
    ]
    assert not hits, f"README.md names a machine (dated figures go to docs/benchmarks.md): {hits}"


def test_the_readme_cites_no_commit() -> None:
    hits = [
        f"line {n}: {m.group(0)}"
        for n, line in enumerate(README.read_text(encoding="utf-8").splitlines(), start=1)
        for m in HEX_WORD.finditer(line)
        if is_commit_hash(m.group(0))
    ]
    assert not hits, f"README.md cites a commit (history goes to CHANGELOG.md): {hits}"


@pytest.mark.parametrize("doc", doc_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves(doc: Path) -> None:
    missing = [
        target for target in relative_links(doc.read_text(encoding="utf-8")) if target and not (doc.parent / target).exists()
    ]
    assert not missing, f"{doc.relative_to(REPO)} links to missing paths: {missing}"


@pytest.mark.parametrize("doc", doc_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_no_paragraph_runs_over_15_lines(doc: Path) -> None:
    found = long_paragraphs(doc.read_text(encoding="utf-8"))
    assert not found, (
        f"{doc.relative_to(REPO)}: paragraphs over {MAX_PARAGRAPH_LINES} lines "
        f"(first line, length): {found}; split them into bullets"
    )


def test_the_checks_catch_what_they_are_for() -> None:
    assert MACHINE.search("measured on the 2-core AMD EPYC") and not MACHINE.search("a command")
    assert is_commit_hash("de592e3") and not is_commit_hash("1000000") and not is_commit_hash("deadbeef")
    assert not [m.group(0) for m in HEX_WORD.finditer("colour #ff8800a") if is_commit_hash(m.group(0))]
    assert relative_links("[a](docs/x.md#y) [b](https://x.org) [c](#z) ![d](f.png)") == ["docs/x.md", "f.png"]
    assert relative_links("```\n[a](nowhere.md)\n```") == []
    paragraph = "\n".join(["word"] * 16)
    assert long_paragraphs(paragraph) == [(1, 16)]
    assert long_paragraphs("\n".join(["* item"] + ["  continued"] * 20)) == []
    assert long_paragraphs("\n".join(["| a |"] * 20)) == []
    assert long_paragraphs("```\n" + paragraph + "\n```") == []
