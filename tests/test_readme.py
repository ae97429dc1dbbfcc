"""The README's two commands and .ci/run stay in step."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## The two commands", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", section, flags=re.S)


def test_readme_has_two_commands_and_ci_runs_the_test_one():
    commands = readme_commands()
    assert len(commands) == 2
    run_main, run_tests = commands
    assert "pip install ." in run_main and "data/sample" in run_main
    assert "pytest" in run_tests
    ci = (ROOT / ".ci" / "run").read_text()
    assert run_tests.strip() in ci.splitlines()


def test_sample_rig_is_small_and_complete():
    sample = ROOT / "data" / "sample"
    total = sum(p.stat().st_size for p in sample.rglob("*") if p.is_file())
    assert total < 2_000_000
    assert (sample / "rig.toml").is_file() and (sample / "truth.json").is_file()
