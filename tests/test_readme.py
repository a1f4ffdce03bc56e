import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs_as_written():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README.md has no python example"
    for code in blocks:
        exec(compile(code, str(README), "exec"), {})


def test_readme_quickstart_is_two_commands_and_ci_runs_the_test_one():
    quickstart = re.search(r"## Quickstart\n\n```bash\n(.*?)```", README.read_text(), flags=re.S).group(1)
    commands = [line for line in quickstart.splitlines() if line.strip()]
    assert len(commands) == 2
    assert commands[1] in (README.parent / ".ci" / "run").read_text()
