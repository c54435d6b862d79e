"""The README stays one screen, and the documentation leads somewhere: every relative link to a
file (and heading) that exists, every path and module of the repository it names to one that
is there."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
MAX_README_LINES = 150

# [text](target) and ![alt](target); the target ends at whitespace or ")"
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)[^)]*\)")


def links(text: str) -> list[tuple[int, str]]:
    """(line, target) of every Markdown link outside code blocks and code spans."""
    found, fenced = [], False
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced or line.startswith("    "):
            continue
        found += [(n, m[1]) for m in LINK.finditer(re.sub(r"`[^`]*`", "", line))]
    return found


def relative(target: str) -> bool:
    return not re.match(r"[a-z][a-z0-9+.-]*:", target) and not target.startswith("#")


def anchors(text: str) -> set[str]:
    """GitHub's anchors of a page's headings."""
    slugs = set()
    for line in text.splitlines():
        if m := re.match(r"#{1,6} (.*)", line):
            slug = re.sub(r"[^\w\- ]", "", m[1].strip().lower().replace("`", ""))
            slugs.add(slug.replace(" ", "-"))
    return slugs


def broken_links(page: Path, root: Path = ROOT) -> list[str]:
    text = page.read_text()
    broken = []
    for n, target in links(text):
        path, _, anchor = target.partition("#")
        if not relative(target) and not (target.startswith("#") and anchor):
            continue
        file = (page.parent / path).resolve() if path else page
        where = f"{page.relative_to(root)}:{n}: {target}"
        if not file.exists():
            broken.append(f"{where}: no such file")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file.read_text()):
            broken.append(f"{where}: no heading #{anchor} in {file.relative_to(root)}")
    return broken


# services/learner/ring.py, tests/data/README.md; taskpref.schemas.files, taskpref.tools.cli
PATH = re.compile(r"(?<![\w./-])((?:services|schemas|tools|tests|deploy)/[\w./-]*[\w/])")
MODULE = re.compile(r"(?<![\w.])taskpref(?:\.\w+)+")


def missing_names(page: Path, root: Path = ROOT) -> list[str]:
    """The repository paths and `taskpref.` modules a page names that are not there (a name
    with a placeholder or a wildcard, `<robot>` or `*.toml`, is a pattern, not a path)."""
    missing = []
    for n, line in enumerate(page.read_text().splitlines(), 1):
        for m in PATH.finditer(line):
            pattern = line[m.end():m.end() + 1] in ("<", "*", "{")
            if not pattern and not (root / m[1]).exists():
                missing.append(f"{page.relative_to(root)}:{n}: {m[1]}")
        for m in MODULE.finditer(line):
            parts = m[0].split(".")[1:]
            found = 0
            for i in range(1, len(parts) + 1):
                base = root.joinpath(*parts[:i])
                if base.with_suffix(".py").is_file() or (base / "__init__.py").is_file() or (
                        i == 1 and base.is_dir()):
                    found = i
            if found < len(parts) - 1:  # the last part may be a name in the module
                missing.append(f"{page.relative_to(root)}:{n}: {m[0]}")
    return missing


def test_every_relative_link_names_a_file_that_exists():
    broken = [b for page in PAGES for b in broken_links(page)]
    assert broken == [], "\n".join(broken)


def test_every_path_and_module_named_is_there():
    missing = [m for page in PAGES for m in missing_names(page)]
    assert missing == [], "\n".join(missing)


def test_the_readmes_table_lists_every_page():
    table = README.read_text().split("| page |", 1)[1].split("\n\n", 1)[0]
    listed = set(re.findall(r"\]\(docs/([\w-]+\.md)\)", table))
    assert listed == {p.name for p in PAGES[1:]}


def test_the_readme_is_one_screen():
    lines = len(README.read_text().splitlines())
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines (at most {MAX_README_LINES})"


def test_a_broken_link_is_found(tmp_path):
    (tmp_path / "there.md").write_text("# Here we are\n")
    page = tmp_path / "page.md"
    page.write_text("# A page\n[ok](there.md) [ok](there.md#here-we-are) [web](https://x.org/y)"
                    " [up](#a-page)\n[gone](missing.md) ![gone](img/none.png)"
                    " [no](there.md#elsewhere) [no](#nowhere)\n"
                    "`[code](not-a-link.md)`\n\n    [indented](code.md)\n")
    found = broken_links(page, tmp_path)
    assert [f.split(": ", 1)[1] for f in found] == [
        "missing.md: no such file", "img/none.png: no such file",
        "there.md#elsewhere: no heading #elsewhere in there.md",
        "#nowhere: no heading #nowhere in page.md"]


def test_a_path_or_module_that_moved_is_found(tmp_path):
    (tmp_path / "services" / "core").mkdir(parents=True)
    (tmp_path / "services" / "core" / "__init__.py").write_text("")
    (tmp_path / "services" / "core" / "model.py").write_text("")
    page = tmp_path / "page.md"
    page.write_text("`services/core/model.py`, services/core/, `taskpref.services.core.model.X`,"
                    " services/<name>/main.py, deploy/*.toml\n"
                    "`taskpref.services.core.model.X.y` and services/learner/core/model.py\n")
    assert missing_names(page, tmp_path) == [
        "page.md:2: services/learner/core/model.py", "page.md:2: taskpref.services.core.model.X.y"]
