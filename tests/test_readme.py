import re
import subprocess
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs_as_written():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README.md has no python example"
    for code in blocks:
        exec(compile(code, str(README), "exec"), {})


def test_readme_quickstart_is_two_commands_and_ci_runs_them_as_written():
    quickstart = re.search(r"## Quickstart\n\n```bash\n(.*?)```", README.read_text(), flags=re.S).group(1)
    commands = [line for line in quickstart.splitlines() if line.strip()]
    assert len(commands) == 2
    assert commands[0].endswith("gats-mm demo") and '".[demo]"' in commands[0]
    assert '".[test]"' in commands[1] and commands[1].endswith("pytest")
    # .ci/run reads them from the README with its `quickstart` function, and copies neither.
    ci = (README.parent / ".ci" / "run").read_text()
    assert all(command not in ci for command in commands)
    function = re.search(r"^quickstart\(\) \{\n.*?^\}\n", ci, flags=re.S | re.M).group(0)
    for n, command in enumerate(commands, 1):
        script = f"{function}quickstart {n}"
        read = subprocess.run(["bash", "-c", script], cwd=README.parent, capture_output=True, text=True, check=True)
        assert read.stdout == command + "\n"
    assert 'bash -c "$first"' in ci and 'bash -c "$second"' in ci
