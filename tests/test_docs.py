"""The docs ship with the repository: no text points outside it, and every docs link resolves.

(a) No file of the repository (package, configs, tests, benchmarks, notebooks, README, docs, CI)
names a document that is not in the repository: the design notes the project was built from, or
a section sign that is not the paper's ("paper" followed by a section sign and 3.4 is fine; a
bare section sign and 2.3 pointed at one of those notes).
(b) Every ``docs/<page>.md#<anchor>`` reference anywhere in the repository, and every relative
link between the docs pages, names an existing page and one of its headings' anchors (GitHub's
slugs: lower case, punctuation dropped, spaces to hyphens, ``-1``, ``-2`` for repeats).
"""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SKIP_DIRS = {".git", "__pycache__", ".ruff_cache", ".pytest_cache", ".ipynb_checkpoints", "build"}
# Built by concatenation so that this file does not name them itself.
OUTSIDE = tuple(
  name + ".md"
  for name in (
    "DESIGN",
    "METRICS",
    "SMPL",
    "STACK",
    "STYLE",
    "STYLE_REVIEW",
    "RELEASE",
    "interfaces",
  )
) + (".." + "/shared", "/work/" + "shared")
# A section sign that is not the paper's points at one of those documents (notebooks' JSON may
# escape it).
SECTION_SIGNS = (chr(0xA7), "\\" + "u00a7")
BARE_SECTION = re.compile(
  r"(?<![Pp]aper )(?<![Pp]aper's )(?:" + "|".join(map(re.escape, SECTION_SIGNS)) + ")"
)
DOCS_REF = re.compile(r"\bdocs/([A-Za-z0-9_][\w./-]*?\.md)(?:#([\w-]+))?")
MD_LINK = re.compile(r"\]\(([^)\s]*)\)")


def _text_files():
  for path in sorted(ROOT.rglob("*")):
    rel = path.relative_to(ROOT)
    if any(p in SKIP_DIRS or p.endswith(".egg-info") or p.startswith(".venv") for p in rel.parts):
      continue
    if not path.is_file() or path.stat().st_size > 2_000_000:
      continue
    data = path.read_bytes()
    if b"\0" in data:
      continue
    try:
      yield rel, data.decode("utf-8")
    except UnicodeDecodeError:
      continue


def slug(heading: str) -> str:
  """GitHub's anchor of a heading's text."""
  text = re.sub(r"`|\*\*|\*", "", heading.strip().lower())
  text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
  return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(page: pathlib.Path) -> set[str]:
  """The anchors of a Markdown page's headings (fenced code blocks skipped)."""
  found, seen, fenced = set(), {}, False
  for line in page.read_text(encoding="utf-8").splitlines():
    if line.lstrip().startswith("```"):
      fenced = not fenced
      continue
    m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
    if m and not fenced:
      base = slug(m.group(1))
      n = seen.get(base, 0)
      seen[base] = n + 1
      found.add(base if n == 0 else f"{base}-{n}")
  return found


@pytest.mark.parametrize(
  "heading, anchor",
  [
    ("The SMPL body frame and global_orient", "the-smpl-body-frame-and-global_orient"),
    ("Valid, invalid and n/a", "valid-invalid-and-na"),
    ("Differences from the authors' release", "differences-from-the-authors-release"),
    ("`index.json` (v1)", "indexjson-v1"),
  ],
)
def test_slug_follows_github(heading, anchor):
  assert slug(heading) == anchor


def test_anchors_number_repeated_headings(tmp_path):
  page = tmp_path / "p.md"
  page.write_text("# A\n## Notes\n```\n# not a heading\n```\n## Notes\n### E_com and E_cop\n")
  assert anchors(page) == {"a", "notes", "notes-1", "e_com-and-e_cop"}


def _outside_pointers():
  bad = []
  for rel, text in _text_files():
    for n, line in enumerate(text.splitlines(), 1):
      hits = [name for name in OUTSIDE if name in line]
      if BARE_SECTION.search(line):
        hits.append("a section sign that is not the paper's")
      if hits:
        bad.append(f"{rel}:{n}: {', '.join(hits)}: {line.strip()[:100]}")
  return bad


def test_no_file_points_outside_the_repository():
  bad = _outside_pointers()
  assert not bad, f"{len(bad)} lines point at documents outside the repository:\n" + "\n".join(bad)


def test_the_checker_finds_an_outside_pointer(tmp_path, monkeypatch):
  sec = SECTION_SIGNS[0]
  (tmp_path / "m.py").write_text(f'"""See {"DESIGN"}.md {sec}2.3 and paper {sec}3.4."""\n')
  (tmp_path / "n.py").write_text(f'"""The batch of {sec}2.3; the paper\'s {sec}4."""\n')
  (tmp_path / "ok.py").write_text(f'"""See docs/data.md#the-batch and paper {sec}3.4."""\n')
  monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
  bad = _outside_pointers()
  assert [b.split(":")[0] for b in bad] == ["m.py", "n.py"]


def test_docs_references_name_existing_pages_and_anchors():
  pages = {p.relative_to(DOCS).as_posix(): p for p in DOCS.rglob("*.md")}
  assert {"README.md", "conventions.md", "data.md", "metrics.md", "body.md", "design.md"} <= set(
    pages
  )
  known = {name: anchors(p) for name, p in pages.items()}
  bad, count = [], 0
  for rel, text in _text_files():
    refs = [(m.group(1), m.group(2)) for m in DOCS_REF.finditer(text)]
    if rel.parts[0] == "docs":
      # Relative links between the pages: "data.md#the-batch", "#anchor", "../README.md".
      for target in MD_LINK.findall(text):
        if "://" in target or target.startswith("mailto:"):
          continue
        page, _, anchor = target.partition("#")
        resolved = (DOCS / rel.relative_to("docs")).parent / page if page else ROOT / rel
        if page and not resolved.resolve().is_relative_to(DOCS.resolve()):
          if not resolved.exists():
            bad.append(f"{rel}: link {target!r}: no such file")
          continue
        name = resolved.resolve().relative_to(DOCS.resolve()).as_posix()
        refs.append((name, anchor or None))
    for page, anchor in refs:
      count += 1
      if page not in known:
        bad.append(f"{rel}: docs/{page} does not exist (pages: {sorted(known)})")
      elif anchor is not None and anchor not in known[page]:
        bad.append(f"{rel}: docs/{page}#{anchor} names no heading of docs/{page}")
  assert count > 0
  assert not bad, "\n".join(bad)
