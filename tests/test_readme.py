"""The README's Python examples run as written (in a scratch folder)."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks(section: str) -> list[str]:
    text = README.read_text()
    start = text.index(f"## {section}\n")
    end = text.find("\n## ", start + 1)
    return re.findall(r"```python\n(.*?)```", text[start:end if end > 0 else None], re.S)


def test_from_python_section_runs(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks("From Python")
    assert blocks, "README has no python block under 'From Python'"
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        exec(compile(code, str(README), "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "RMSE" in out and "sensor frames" in out and "on the identified model" in out
    assert "run completed after 8025 samples" in out
    assert (tmp_path / "model.toml").exists() and (tmp_path / "model.png").exists()


def _parsers():
    """Every (command, argparse parser) of ``hil``, nested subcommands included."""
    import argparse
    from hil.cli import build_parser
    out, todo = [], [("hil", build_parser())]
    while todo:
        name, p = todo.pop()
        out.append((name, p))
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                todo += [(f"{name} {n}", sp) for n, sp in a.choices.items()]
    return out


def test_the_readme_cli_section_matches_the_parser():
    # every option of every command is in the README's CLI section, and every option the
    # section names exists: a renamed or new option fails here until the README follows
    text = README.read_text()
    start = text.index("## The CLI\n")
    section = text[start:text.index("\n## ", start + 1)]
    options = {}
    for name, p in _parsers():
        for a in p._actions:
            for s in a.option_strings:
                if s.startswith("--") and s not in ("--help",):
                    options.setdefault(s, set()).add(name)
    named = set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", section))
    missing = sorted(o for o in options if o not in named)
    unknown = sorted(o for o in named if o not in options)
    assert not missing, f"options of hil not in README's CLI section: {missing}"
    assert not unknown, f"options in README's CLI section that hil does not have: {unknown}"


def test_hil_version_names_the_bench_and_the_protocol(capsys):
    import pytest
    from hil.cli import main
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert re.fullmatch(r"hil \d+\.\d+\.\d+ \(protocol: DBC piezo-hil \d+\)\n", capsys.readouterr().out)


def test_the_pytest_example_runs_with_the_plugin(tmp_path):
    # the README's bench sequence, run by pytest in a process of its own: the plugin comes in
    # through the pytest11 entry point of the installed package, not through this suite
    import subprocess
    import sys
    code = _python_blocks("Bench sequences as pytest tests")
    assert len(code) == 1
    (tmp_path / "test_bench_sequence.py").write_text(code[0])
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_bench_sequence.py",
                        "--junitxml=report.xml"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 passed" in r.stdout
    import xml.etree.ElementTree as ET
    suite = ET.parse(tmp_path / "report.xml").getroot().find("testsuite")
    assert suite.get("tests") == "4" and suite.get("failures") == "0"
