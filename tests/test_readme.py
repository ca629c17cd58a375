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
