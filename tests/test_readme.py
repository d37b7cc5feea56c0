"""The README's two fresh-machine commands stay true: CI runs exactly the documented test command."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bash_blocks(text: str) -> list[str]:
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci_lines = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines() if ln.startswith("python3 -m venv")]
    assert len(ci_lines) == 1
    assert ci_lines[0] in _bash_blocks(readme)


def test_readme_has_a_demo_command_that_installs_and_runs_sfcli_demo():
    blocks = [b for b in _bash_blocks((ROOT / "README.md").read_text()) if b.startswith("python3 -m venv")]
    assert len(blocks) == 2
    demo = [b for b in blocks if b.endswith("sfcli demo")]
    assert len(demo) == 1 and "torch==2.13.0" in demo[0]


DOCS = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").rglob("*.md"))]
# issue numbers, session words and commit hashes (not a hash inside a file name: resnet50-0676ba61)
DIARY = re.compile(r"\bissue \d+|\bthis session\b|\bfinal code\b"
                   r"|(?<!-)\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b", flags=re.I)


def test_the_readme_is_one_screenful_that_starts_with_what_it_does():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200
    first = "\n".join(lines[:40])
    assert "SOLOFusion" in first and first.count("python3 -m venv") == 2


def test_the_diary_pattern_finds_hashes_and_issue_numbers_but_not_file_names():
    assert [m.group(0) for m in DIARY.finditer("ran at 45e7846 for issue 35, this session")] == [
        "45e7846", "issue 35", "this session"]
    assert DIARY.search("resnet50-0676ba61.pth, 2026-12-24, deadbeef, 1234567") is None


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_docs_read_as_todays_not_as_a_diary(path):
    assert [m.group(0) for m in DIARY.finditer(path.read_text())] == []


@pytest.mark.parametrize("path", [*DOCS, ROOT / "benchmarks" / "README.md"], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_at_a_file(path):
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text())
    missing = [link for link in links if "://" not in link and not (path.parent / link).exists()]
    assert missing == []
