"""The documents: the generated summary of docs/RESULTS.md is current, the page stays short, every claim
points at a section that exists and quotes its numbers, relative links resolve, and docs/dqn.md and
docs/PERFORMANCE.md hold no dated diary headings (docs/notes/ is where the history goes)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = DOCS / "RESULTS.md"


def _load_make_summary():
    spec = importlib.util.spec_from_file_location("make_summary", DOCS / "make_summary.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ms = _load_make_summary()
CLAIMS = ms.load_claims()


def _markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def _strip_code(text: str) -> str:
    """The text without fenced code blocks and inline code spans (links there are not links)."""
    text = re.sub(r"(?ms)^```.*?^```[^\n]*$", "", text)
    return re.sub(r"`[^`\n]*`", "", text)


def _anchors(path: Path) -> set[str]:
    """GitHub's anchors for the headings of ``path`` (a repeated heading gets -1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for heading in ms.headings(path.read_text()):
        base = ms.anchor(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def _section_text(path: Path, heading: str) -> str:
    """The text under ``heading`` down to the next heading of the same or a higher level."""
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        m = re.match(r"(#{1,6}) +(.+?) *$", line)
        if m and m.group(2) == heading:
            level = len(m.group(1))
            body = []
            for rest in lines[i + 1:]:
                n = re.match(r"(#{1,6}) ", rest)
                if n and len(n.group(1)) <= level:
                    break
                body.append(rest)
            return "\n".join(body)
    raise AssertionError(f"{path.name}: no heading {heading!r}")


def test_the_summary_of_results_md_is_what_the_claims_render():
    block = ms.current_block(RESULTS.read_text())
    assert block is not None, "docs/RESULTS.md has no <!-- BEGIN summary --> block"
    assert block == ms.render(CLAIMS), "stale summary: run python docs/make_summary.py"
    assert ms.main(["--check"]) == 0


def test_the_summary_sits_right_after_the_title():
    text = RESULTS.read_text()
    head = text[:text.index(ms.BEGIN)]
    assert head.startswith("# ") and not re.search(r"(?m)^#{2,6} ", head), "only the title's paragraph above it"
    assert re.search(r"(?m)^## .+$", text).group(0) == "## Summary"


def test_writing_the_summary_is_idempotent(tmp_path):
    page = tmp_path / "RESULTS.md"
    page.write_text("# Results\n\nIntro.\n\n## A section\n\ntext\n")
    claims = [dict(CLAIMS[0], section="A section")]
    once = ms.updated(page.read_text(), ms.render(claims))
    assert once.startswith("# Results\n\nIntro.\n\n" + ms.BEGIN)
    assert ms.updated(once, ms.render(claims)) == once
    assert ms.updated(RESULTS.read_text(), ms.render(CLAIMS)) == RESULTS.read_text()


def test_results_md_is_at_most_40_kib():
    size = RESULTS.stat().st_size
    assert size <= 40 * 1024, f"docs/RESULTS.md is {size} bytes; move detail or history to docs/notes/"


def test_there_are_five_to_eight_claims_each_with_a_command():
    assert 5 <= len(CLAIMS) <= 8
    for c in CLAIMS:
        assert c["command"].strip() and c["number"].strip() and c["claim"].strip(), c


@pytest.mark.parametrize("claim", CLAIMS, ids=[c["question"] for c in CLAIMS])
def test_each_claim_points_at_a_section_that_holds_its_numbers(claim):
    doc = DOCS / claim.get("doc", "RESULTS.md")
    assert claim["section"] in ms.headings(doc.read_text()), f"{doc.name}: no heading {claim['section']!r}"
    section = _section_text(doc, claim["section"])
    for number in re.findall(r"\d[\d,.]*\d|\d", claim["number"] + " " + claim["ci"]):
        assert number in section, f"{number} of {claim['question']!r} is not in {doc.name} {claim['section']!r}"
    assert ms.check_sections(CLAIMS) == []


@pytest.mark.parametrize("path", _markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_at_existing_files_and_headings(path):
    text = _strip_code(path.read_text())
    bad = []
    for target in re.findall(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto: ...
            continue
        file_part, _, fragment = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif fragment and dest.suffix == ".md" and fragment not in _anchors(dest):
            bad.append(f"{target}: no heading with that anchor in {dest.relative_to(ROOT)}")
    assert not bad, f"{path.relative_to(ROOT)}: " + "; ".join(bad)


def test_every_figure_in_docs_figures_that_a_doc_names_exists():
    names = set()
    for path in _markdown_files():
        names |= set(re.findall(r"figures/([\w.-]+\.png)", path.read_text()))
    assert names, "no figure links found"
    missing = sorted(n for n in names if not (DOCS / "figures" / n).exists())
    assert not missing, missing


@pytest.mark.parametrize("name", ["dqn.md", "PERFORMANCE.md"])
def test_design_docs_have_no_dated_diary_headings(name):
    dated = [line for line in (DOCS / name).read_text().splitlines()
             if re.match(r"#{1,6} ", line) and re.search(r"\b20\d\d-\d\d-\d\d\b", line)]
    assert not dated, f"docs/{name}: dated headings belong in docs/notes/: {dated}"


def test_a_study_writes_its_table_into_the_doc_that_holds_its_section(tmp_path, monkeypatch):
    """fleet_study.py and transfer.py --write-docs --doc FILE: the section is replaced where it is, in FILE;
    a --doc outside docs/ or not Markdown is refused by name."""
    import argparse

    from cw_marl.viz import results_doc

    monkeypatch.setattr(results_doc, "ROOT", tmp_path)
    notes = tmp_path / "docs" / "notes" / "tuning.md"
    notes.parent.mkdir(parents=True)
    notes.write_text("# Notes\n\n<!-- BEGIN run_a -->\nold table\n<!-- END run_a -->\n\nafter\n")
    ap = argparse.ArgumentParser()
    results_doc.add_doc_arguments(ap, "run_a", "Run A")
    args = ap.parse_args(["--write-docs", "--doc", "docs/notes/tuning.md"])
    assert results_doc.write_study_doc(args, "| new | table |\n") == notes.resolve()
    text = notes.read_text()
    assert "old table" not in text and "## Run A\n\n| new | table |" in text and text.endswith("after\n")
    assert results_doc.write_study_doc(ap.parse_args([]), "x") is None  # without --write-docs: nothing
    for bad in ("README.md", "docs/notes/tuning.txt", "docs/../x.md"):
        with pytest.raises(ValueError, match="--doc must be a .md file under docs/"):
            results_doc.doc_path(ap.parse_args(["--doc", bad]))
