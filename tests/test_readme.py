"""The README's two fresh-machine commands stay true: CI runs exactly the documented test command."""
import re
from pathlib import Path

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
