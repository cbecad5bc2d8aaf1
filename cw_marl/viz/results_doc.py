"""Regenerate marked sections of ``docs/RESULTS.md`` (``<!-- BEGIN name -->`` ... ``<!-- END name -->``)."""

from __future__ import annotations

from pathlib import Path


def write_section(path: Path, name: str, body: str) -> None:
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    header = "# Results\n\nEvery number here comes from a command in this repository, named beside it.\n"
    text = path.read_text() if path.exists() else header
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


#: the repository root: a study's ``--doc`` is a path under it
ROOT = Path(__file__).resolve().parents[2]


def add_doc_arguments(ap, section: str, title: str, doc: str = "docs/RESULTS.md") -> None:
    """A study's ``--write-docs``, ``--doc``, ``--section`` and ``--title`` (argparse): where its table
    goes. ``doc`` is the file that holds the section today (RESULTS.md or a page of docs/notes/), so a rerun
    of the command written beside a table replaces that table where it is."""
    ap.add_argument("--write-docs", action="store_true", help=f"write the table into --doc (default {doc})")
    ap.add_argument("--doc", default=doc, help="the Markdown file, under the repository, that holds --section")
    ap.add_argument("--section", default=section, help="the section of --doc that --write-docs writes")
    ap.add_argument("--title", default=title, help="the section's heading")


def doc_path(args) -> Path:
    """``args.doc`` as a path, or ``ValueError`` naming ``--doc`` where it is not a .md file under docs/
    (call it right after parsing: a bad flag must not wait for the study to end)."""
    path = (ROOT / args.doc).resolve()
    if path.suffix != ".md" or (ROOT / "docs").resolve() not in path.parents:
        raise ValueError(f"--doc must be a .md file under docs/, got {args.doc!r}")
    return path


def write_study_doc(args, md: str) -> Path | None:
    """With ``args.write_docs``, put ``md`` under ``args.title`` into section ``args.section`` of
    :func:`doc_path`; returns the file written."""
    if not args.write_docs:
        return None
    path = doc_path(args)
    write_section(path, args.section, f"## {args.title}\n\n" + md)
    return path
