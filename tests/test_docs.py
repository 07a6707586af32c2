"""The docs ship with the repository: no text points outside it, and every docs link resolves.

(a) No file of the repository (package, configs, tests, benchmarks, notebooks, README, docs, CI)
names a document that is not in the repository: the design notes the project was built from, or
a section sign that is not the paper's ("paper" followed by a section sign and 3.4 is fine; a
bare section sign and 2.3 pointed at one of those notes).
(b) Every ``docs/<page>.md#<anchor>`` reference anywhere in the repository, and every relative
link between the docs pages, names an existing page and one of its headings' anchors (GitHub's
slugs: lower case, punctuation dropped, spaces to hyphens, ``-1``, ``-2`` for repeats).
(c) The README follows the tree: its Layout section names every package and module of
``frappe_jax`` and nothing that does not exist, its Command line section every subcommand of
``cli.build_parser``, its Benchmarks section every ``benchmarks/bench_*.py``.
"""

import ast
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


def _readme_section(title: str) -> str:
  """The text of the README's ``## <title>`` section (up to the next ``## `` heading)."""
  text = (ROOT / "README.md").read_text(encoding="utf-8")
  m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
  assert m, f"README.md has no '## {title}' section"
  return m.group(1)


PATH_TOKEN = re.compile(r"`([\w.-]+(?:/[\w.-]*)*)`")


def layout_paths(section: str) -> list[str]:
  """The repository paths a Layout section names, relative to the root.

  A block is a bullet (with its indented continuation lines) or a paragraph. A backticked token
  is a path when it holds a ``/`` or ends in ``.py``. A block whose first path is a package
  folder (``frappe_jax/body/``) names its modules relative to it (``model.py``); any other path
  is relative to the root."""
  blocks = re.split(r"\n(?=- )|\n\s*\n", section)
  found = []
  for block in blocks:
    tokens = [t for t in PATH_TOKEN.findall(block) if "/" in t or t.endswith(".py")]
    base = (
      tokens[0]
      if tokens and tokens[0].startswith("frappe_jax/") and tokens[0].endswith("/")
      else ""
    )
    for i, token in enumerate(tokens):
      relative = base and i > 0 and not token.startswith("frappe_jax/")
      found.append(base + token if relative else token)
  return found


def test_layout_parser_resolves_modules_against_their_package():
  section = (
    "Leaves:\n\n- `frappe_jax/body/`: `model.py` (a `.pkl` reader), `io.py`.\n"
    "- `frappe_jax/cli.py`: the CLI, `get_config()`.\n\nBeside: `configs/`, `tests/x.py`.\n"
  )
  assert layout_paths(section) == [
    "frappe_jax/body/",
    "frappe_jax/body/model.py",
    "frappe_jax/body/io.py",
    "frappe_jax/cli.py",
    "configs/",
    "tests/x.py",
  ]


def test_readme_layout_matches_the_tree():
  listed = layout_paths(_readme_section("Layout"))
  missing = [p for p in listed if not (ROOT / p).exists()]
  assert not missing, f"README.md's Layout names paths that do not exist: {missing}"
  package = ROOT / "frappe_jax"
  expected = {
    f"{p.parent.relative_to(ROOT).as_posix()}/"
    for p in package.rglob("__init__.py")
    if p.parent != package
  } | {p.relative_to(ROOT).as_posix() for p in package.rglob("*.py") if p.name != "__init__.py"}
  unlisted = sorted(expected - set(listed))
  assert not unlisted, f"README.md's Layout leaves out: {unlisted}"


def test_readme_lists_every_command_and_benchmark():
  tree = ast.parse((ROOT / "frappe_jax" / "cli.py").read_text(encoding="utf-8"))
  commands = {
    node.args[0].value
    for node in ast.walk(tree)
    if isinstance(node, ast.Call)
    and getattr(node.func, "attr", None) == "add_parser"
    and node.args
    and isinstance(node.args[0], ast.Constant)
  }
  assert {"train", "eval", "synth", "prepare"} <= commands
  rows = set(re.findall(r"^\| `([\w-]+)` \|", _readme_section("Command line"), flags=re.M))
  assert rows == commands, (
    f"README.md's Command line: missing {sorted(commands - rows)}, extra {sorted(rows - commands)}"
  )
  benchmarks = {p.name for p in (ROOT / "benchmarks").glob("bench_*.py")}
  named = set(re.findall(r"`(bench_\w+\.py)`", _readme_section("Benchmarks")))
  assert benchmarks <= named, f"README.md's Benchmarks leaves out {sorted(benchmarks - named)}"
