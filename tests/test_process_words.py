"""The project speaks of itself: no words about how it was built (work sessions, issue numbers, the machine on
a given day, a first-person reading) in the docs, the changelog, the examples, the benchmarks, the experiments,
the tests or the sources. Dates and commit hashes say when; the text says what changed."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve()

ORDINALS = ("first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|"
            "fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth")
PATTERNS = [
    re.compile(rf"\b({ORDINALS}|\d+(st|nd|rd|th)) sessions?\b", re.IGNORECASE),
    re.compile(r"\bthis session\b(?! token)", re.IGNORECASE),
    re.compile(r"\bissues?\s*#?\d+\b", re.IGNORECASE),
    re.compile(r"\bthe VM today\b|\btoday's VM\b", re.IGNORECASE),
    re.compile(r"\bmy (first )?reading\b", re.IGNORECASE),
]
# (folder or file, glob): what the rule covers
SCOPE = [("README.md", None), ("CHANGELOG.md", None), ("docs", "**/*.md"), ("examples", "**/*"),
         ("benchmarks", "**/*"), ("experiments", "**/*"), ("tests", "**/*.py"), ("src", "**/*.py")]


def files_in_scope() -> list[Path]:
    found = []
    for name, glob in SCOPE:
        base = ROOT / name
        candidates = [base] if glob is None else sorted(base.glob(glob))
        for path in candidates:
            if path.is_file() and path.resolve() != THIS and "__pycache__" not in path.parts:
                found.append(path)
    return found


def process_words(text: str) -> list[tuple[int, str]]:
    """(line number, the matched words) for every process word in ``text``."""
    hits = []
    for number, line in enumerate(text.splitlines(), 1):
        for pattern in PATTERNS:
            for match in pattern.finditer(line):
                hits.append((number, match.group(0)))
    return hits


def test_the_patterns_catch_process_words_and_leave_the_product_alone():
    # each example in two parts joined at run time, so that this file does not itself hold the words it forbids
    parts = [("the twelfth", "session's settings"), ("ninth to thirteenth", "sessions"), ("issue", "13's goal"),
             ("(issue", "#5)"), ("on the VM", "today"), ("this", "session"), ("my", "reading of it"),
             ("in the 14th", "session")]
    caught = [" ".join(p) for p in parts]
    kept = ["the ranking page's session token", "a stale iteration/session is refused", "2026-12-21 at 5b4606b",
            "one session per browser", "no issues found", "a tab left open from an earlier session/iteration",
            "this session token"]
    for text in caught:
        assert process_words(text), text
    for text in kept:
        assert not process_words(text), text


def test_no_process_words_in_the_project():
    paths = files_in_scope()
    assert any(p.name == "README.md" for p in paths) and any(p.suffix == ".py" for p in paths)
    hits = []
    for path in paths:
        raw = path.read_bytes()
        if b"\0" in raw:  # binary
            continue
        for number, words in process_words(raw.decode("utf-8", errors="replace")):
            hits.append(f"{path.relative_to(ROOT)}:{number}: {words!r}")
    assert not hits, "process words (say the date or what changed instead):\n" + "\n".join(hits)
