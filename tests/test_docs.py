"""The user documentation stays small, self-contained and free of dead links.

- README.md is at most 8000 characters, names the two set-up commands, has one results table linking
  docs/results.md and at most 8 known limitations, each linking a doc.
- No document points into ``../shared`` (design notes outside the repository that a user does not have).
- Every relative Markdown link in README.md, DEVELOPERS.md, CHANGELOG.md and docs/**/*.md resolves to a file or
  folder inside the repository, and its ``#anchor`` (when the target is Markdown) to a heading there.
- Every repository path written in backticks in README.md, DEVELOPERS.md and docs/*.md exists, and every dotted
  ``flightstack.`` / ``sim.`` name there imports (module, then attributes).
- Every ``flightstack ...`` command line they show (in shell blocks, or inline with an option) parses with the
  real command-line parser.
"""

from __future__ import annotations

import importlib
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_CHARS = 8000

# Files and dotted names the docs may mention before they exist (none now: every one must exist).
MISSING_UNTIL_MERGE: dict[str, str] = {}
MISSING_NAMES_UNTIL_MERGE: set[str] = set()


def _docs() -> list[Path]:
    files = [README, ROOT / "DEVELOPERS.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [f for f in files if f.is_file()]


def _without_code_blocks(text: str) -> str:
    return re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    s = re.sub(r"[`*_]", "", heading.strip().lower())
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _without_code_blocks(path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            base = _slug(m.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def _links(path: Path) -> list[str]:
    text = _without_code_blocks(path.read_text(encoding="utf-8"))
    text = re.sub(r"`[^`\n]*`", "", text)  # a link inside inline code is an example, not a link
    return re.findall(r"\[[^\]\n]*\]\(([^)\s]+)\)", text)


def _allowed_missing(rel: str) -> bool:
    rel = rel.rstrip("/")
    return rel in MISSING_UNTIL_MERGE or any(rel.startswith(k + "/") for k in MISSING_UNTIL_MERGE)


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8"))
    assert n <= README_MAX_CHARS, f"README.md has {n} characters, at most {README_MAX_CHARS} (move detail to docs/)"


def test_readme_names_the_two_setup_commands():
    text = README.read_text(encoding="utf-8")
    for cmd in ("make demo", "make test"):
        assert cmd in text, f"README.md does not name `{cmd}`"
    assert "Python >= 3.10" in text, "README.md must state the Python version pyproject.toml requires (>= 3.10)"


def test_readme_limitations_are_few_and_linked():
    text = README.read_text(encoding="utf-8")
    section = text.split("## Known limitations", 1)[1].split("\n## ", 1)[0]
    items = [line for line in section.splitlines() if line.startswith("- ")]
    assert 1 <= len(items) <= 8, f"README.md: {len(items)} known limitations, at most 8 (details go to docs/)"
    unlinked = [i for i in items if not re.search(r"\]\((?!https?:)[^)]+\)", i)]
    assert not unlinked, f"README.md: limitations without a link to a doc: {unlinked}"


def test_readme_has_one_results_table_linking_results_md():
    text = README.read_text(encoding="utf-8")
    section = text.split("## Results", 1)[1].split("\n## ", 1)[0]
    assert "(docs/results.md)" in section
    assert section.count("\n|---") == 1, "README.md: the Results section holds exactly one table"


@pytest.mark.parametrize("path", _docs(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_pointer_into_shared(path: Path):
    text = path.read_text(encoding="utf-8")
    assert "../shared" not in text, f"{path.relative_to(ROOT)} points into ../shared, which users do not have"


def dead_links(path: Path, root: Path = ROOT) -> list[str]:
    """The relative links of ``path`` that do not resolve inside ``root`` (with the reason)."""
    bad = []
    for target in _links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path.resolve()
        try:
            rel = dest.relative_to(root.resolve()).as_posix()
        except ValueError:
            bad.append(f"{target} (outside the repository)")
            continue
        if not dest.exists():
            if not _allowed_missing(rel):
                bad.append(f"{target} (no such file: {rel})")
            continue
        if anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target} (no heading #{anchor} in {rel})")
    return bad


@pytest.mark.parametrize("path", _docs(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(path: Path):
    bad = dead_links(path)
    assert not bad, f"{path.relative_to(ROOT)}: dead links: {bad}"


def _mention_docs() -> list[Path]:
    return [README, ROOT / "DEVELOPERS.md"] + sorted((ROOT / "docs").glob("*.md"))


_PATH_RE = re.compile(r"`((?:flightstack|sim|tools|tests|deploy|docs)/[A-Za-z0-9_./-]*)`")
_NAME_RE = re.compile(r"`((?:flightstack|sim)(?:\.[A-Za-z_][A-Za-z0-9_]*)+)")
# file names such as `flightstack.service` or `flightstack.toml` are not module names
_FILE_SUFFIXES = {"service", "toml", "md", "py", "sh", "json", "jsonl", "conf", "d", "rrd", "npz", "example"}


@pytest.mark.parametrize("path", _mention_docs(), ids=lambda p: str(p.relative_to(ROOT)))
def test_mentioned_paths_exist(path: Path):
    text = path.read_text(encoding="utf-8")
    bad = sorted({p for p in _PATH_RE.findall(text) if not (ROOT / p).exists() and not _allowed_missing(p)})
    assert not bad, f"{path.relative_to(ROOT)} mentions paths that do not exist: {bad}"


def _module_exists(dotted: str) -> bool:
    base = ROOT / Path(*dotted.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _resolve_name(dotted: str) -> str | None:
    """Why ``dotted`` does not resolve (longest importable module, then attributes), or None."""
    parts = dotted.split(".")
    for k in range(len(parts), 1, -1):
        mod_name = ".".join(parts[:k])
        if not _module_exists(mod_name):
            continue
        obj = importlib.import_module(mod_name)
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return f"{dotted}: {type(obj).__name__} {mod_name} has no attribute {attr!r}"
            obj = getattr(obj, attr)
        return None
    return f"{dotted}: no such module"


@pytest.mark.parametrize("path", _mention_docs(), ids=lambda p: str(p.relative_to(ROOT)))
def test_mentioned_names_import(path: Path):
    names = sorted({n for n in _NAME_RE.findall(path.read_text(encoding="utf-8"))
                    if n.split(".")[1] not in _FILE_SUFFIXES})
    bad = []
    for name in names:
        pending = [m for m in MISSING_NAMES_UNTIL_MERGE if name == m or name.startswith(m + ".")]
        if pending and not _module_exists(pending[0]):
            continue
        why = _resolve_name(name)
        if why:
            bad.append(why)
    assert not bad, f"{path.relative_to(ROOT)}: {bad}"


def shown_commands(text: str) -> list[str]:
    """``flightstack ...`` command lines in shell blocks, and inline ones that carry an option."""
    out = []
    for block in re.findall(r"^```(?:bash|sh)?\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.splitlines():
            line = line.split(" #")[0].strip()
            if line.startswith("flightstack "):
                out.append(line)
    for cmd in re.findall(r"`(flightstack [^`]+)`", _without_code_blocks(text)):
        if " -" in cmd:
            out.append(" ".join(cmd.split()))
    return out


@pytest.mark.parametrize("path", _mention_docs(), ids=lambda p: str(p.relative_to(ROOT)))
def test_shown_commands_parse(path: Path):
    from flightstack.cli import build_parser

    bad = []
    for cmd in shown_commands(path.read_text(encoding="utf-8")):
        try:
            build_parser().parse_args(shlex.split(cmd)[1:])
        except SystemExit as exc:
            if exc.code not in (0, None):  # --help exits 0
                bad.append(cmd)
    assert not bad, f"{path.relative_to(ROOT)}: command lines the CLI rejects: {bad}"


def test_link_checker_catches_dead_links(tmp_path: Path):
    """The checker itself: a missing file, a link out of the repository and a missing anchor are reported; a
    good link, a good anchor, an in-page anchor, a URL and links in code are not."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "b.md").write_text("# Top\n\n## Numerical pitfalls (2)\n\n```\n# not a heading\n```\n")
    doc = tmp_path / "docs" / "a.md"
    doc.write_text(
        "# A\n[1](missing.md) [2](../../outside.md) [3](b.md#no-such) [4](b.md#numerical-pitfalls-2)"
        " [5](#a) [6](https://example.org/x) `[7](gone.md)`\n```\n[8](gone.md)\n```\n[9](b.md#not-a-heading)\n"
    )
    bad = dead_links(doc, root=tmp_path)
    assert [b.split(" ")[0] for b in bad] == ["missing.md", "../../outside.md", "b.md#no-such", "b.md#not-a-heading"]


def test_command_checker_finds_commands():
    text = "```bash\nflightstack sitl --seed 1   # comment\n```\nuse `flightstack fly --json` or `flightstack run`"
    assert shown_commands(text) == ["flightstack sitl --seed 1", "flightstack fly --json"]
    from flightstack.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["bench", "paper", "--compute-scale", "K"])  # what the check reports
    assert exc.value.code == 2


def test_path_and_name_checkers_catch_missing_ones():
    assert _PATH_RE.findall("`flightstack/no_such.py` and `flightstack/<vehicle>/state`") == ["flightstack/no_such.py"]
    assert _resolve_name("flightstack.types.Plan") is None
    assert "no attribute" in (_resolve_name("flightstack.types.NoSuchName") or "")
    assert "no such module" in (_resolve_name("flightstack.no_such_module") or "")
