"""The documentation describes what is: the README fits on a screen, docs/ and the code's comments
carry no history (that is CHANGELOG.md's), nothing points outside the repository, every path and
module a page names exists, and docs/configuration.md documents exactly the tracker's and the image
processing's fields."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [ROOT / "README.md", *DOCS]

# words that tell how things were rather than how they are
HISTORY = re.compile(
    r"\b[Ss]ession\s+\d+"
    r"|\b[Rr]ound\s+\d+\b"
    r"|\b(?:[Pp]reviously|[Ff]ormerly)\b"
    r"|\bno longer (?:used|needed|supported|does|do|is|are|has|have)\b"
    r"|\b(?:since|until|before|after) (?:session|round|issue|the (?:fix|change|refactor(?:ing)?))\b"
    r"|\b(?:old|new) defaults?\b"
    r"|\bthe defaults? (?:until|since|before|then)\b"
    r"|\b[\d.]+ before (?:session|round|issue)\b"
    r"|\([\w.]+ before\)")
# paths of one machine, not of the repository
OUTSIDE = re.compile(r"(?:/work/|\.\./shared|/home/\w+|/Users/\w+)")
REPO_PATH = re.compile(r"(?<![\w/.~-])((?:trackerd|scripts|tests|config|benchmarks|docs)/[\w./-]*[\w/])")
MODULE = re.compile(r"`(trackerd(?:\.\w+)+)(?!\.?\w)")
FILE_SUFFIXES = {"yaml", "yml", "toml", "json", "jsonl", "service", "md", "png"}
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


def _hits(pattern: re.Pattern, paths) -> list[str]:
    out = []
    for p in paths:
        for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
            for m in pattern.finditer(line):
                out.append(f"{_rel(p)}:{i}: {m.group(0)!r} in {line.strip()[:120]}")
    return out


def test_readme_fits_on_a_screen_and_the_changelog_exists():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 90, f"README.md has {len(lines)} lines (at most 90)"
    changelog = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    assert "## Unreleased" in changelog
    assert re.search(r"^## \d{4}-\d{2}-\d{2}$", changelog, re.M), "CHANGELOG.md: dated sections"


def test_docs_folder_is_small():
    size = sum(p.stat().st_size for p in (ROOT / "docs").rglob("*") if p.is_file())
    assert size < 3 * 2**20, f"docs/ holds {size / 2**20:.2f} MB (under 3 MB)"


@pytest.mark.parametrize("where", ["docs", "code"])
def test_no_history_vocabulary(where):
    paths = PAGES if where == "docs" else sorted((ROOT / "trackerd").rglob("*.py"))
    hits = _hits(HISTORY, paths)
    assert not hits, "history belongs in CHANGELOG.md:\n" + "\n".join(hits)


def test_no_paths_outside_the_repository():
    paths = [*PAGES, ROOT / "CHANGELOG.md", *sorted((ROOT / "trackerd").rglob("*.py")),
             *sorted((ROOT / "benchmarks").rglob("*.md"))]
    hits = _hits(OUTSIDE, paths)
    assert not hits, "\n".join(hits)


def test_named_paths_modules_and_links_exist():
    missing = []
    for page in [*PAGES, *sorted((ROOT / "benchmarks").rglob("*.md"))]:     # CHANGELOG.md names what is gone
        text = page.read_text(encoding="utf-8")
        for m in REPO_PATH.finditer(text):
            path = m.group(1)
            if any(c in path for c in "*<>") or path.endswith(("_", "-")):
                continue
            if not (ROOT / path).exists():
                missing.append(f"{_rel(page)}: {path}")
        for m in MODULE.finditer(text):
            parts = m.group(1).split(".")
            if parts[-1] in FILE_SUFFIXES:
                continue
            if not any((ROOT.joinpath(*parts[:i]).with_suffix(".py")).is_file()
                       or (ROOT.joinpath(*parts[:i]) / "__init__.py").is_file() for i in range(2, len(parts) + 1)):
                missing.append(f"{_rel(page)}: module {m.group(1)}")
        for m in LINK.finditer(text):
            target = m.group(1)
            if "://" in target or target.startswith("mailto:"):
                continue
            resolved = (page.parent / target).resolve()
            if ROOT not in resolved.parents and resolved != ROOT:
                missing.append(f"{_rel(page)}: link {target} leaves the repository")
            elif not resolved.exists():
                missing.append(f"{_rel(page)}: link {target}")
    assert not missing, "\n".join(missing)


def _documented_keys(section: str) -> set[str]:
    """The backticked keys in the first column of the tables of docs/configuration.md's ``section``."""
    text = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    m = re.search(rf"^#+ {re.escape(section)}\n(.*?)(?=^#+ )", text, re.S | re.M)
    assert m, f"docs/configuration.md: no section {section!r}"
    keys = set()
    for line in m.group(1).splitlines():
        if line.startswith("| `"):
            keys.update(re.findall(r"`(\w+)`", line.split("|")[1]))
    return keys


def test_configuration_page_documents_every_field_and_no_other():
    from trackerd.imaging.config import ProcessingConfig
    from trackerd.track.config import AdvancedConfig, TrackerConfig

    for section, fields, extra in (("tracker", TrackerConfig.__struct_fields__, set()),
                                   ("tracker.advanced", AdvancedConfig.__struct_fields__, set()),
                                   ("processing", ProcessingConfig.__struct_fields__, {"workers", "plates", "device"})):
        documented = _documented_keys(section)
        expected = set(fields) | extra
        assert documented == expected, (f"docs/configuration.md, {section}: undocumented "
                                        f"{sorted(expected - documented)}, not fields {sorted(documented - expected)}")
