"""The shape of the code, held by tests (issue 23): who may import whom, how large a class
or a function may grow, and that a campaign's check refuses exactly what a run refuses."""
from __future__ import annotations

import ast
import json
import sys
from pathlib import Path

import pytest

from hil.cli import main
from hil.errors import ConfigError
from hil.run import RunConfig
from hil.run.prepare import prepare
from hil.run.settings import in_campaign, settings

ROOT = Path(__file__).resolve().parents[1]


# -- layering ---------------------------------------------------------------------------------

def _imports(path: Path) -> set[str]:
    out = set()
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.level == 0 and n.module:
            out.add(n.module)
            out |= {f"{n.module}.{a.name}" for a in n.names}
    return out


def _modules(package: str) -> list[Path]:
    found = sorted((ROOT / package.replace(".", "/")).rglob("*.py"))
    assert found, f"{package}: no modules (the layout this test holds is gone)"
    return found


#: (package, the packages it must never import, why)
RULES = [
    ("firmware_model", ("hil", "controllers"), "the node knows nothing of the bench or the controllers"),
    ("controllers", ("hil", "firmware_model"), "controllers know nothing of CAN or the node"),
    ("hil.interfaces", ("hil.run", "hil.records", "hil.scoring", "hil.campaign", "hil.identify", "hil.commands"),
     "a bus back-end knows frames only"),
    ("hil.records", ("hil.run", "hil.campaign", "hil.identify", "hil.commands"), "records never import the run"),
    ("hil.scoring", ("hil.run", "hil.campaign", "hil.identify", "hil.commands"), "scoring never imports the run"),
    ("hil.identify", ("hil.run", "hil.campaign", "hil.commands"), "identification reads logs, never runs"),
    ("hil.run", ("hil.campaign", "hil.identify", "hil.commands"), "a run knows nothing of campaigns"),
    ("hil.campaign", ("hil.commands",), "only the command line imports the commands"),
]


@pytest.mark.parametrize("package,forbidden,why", RULES, ids=[r[0] for r in RULES])
def test_layers_import_only_downwards(package, forbidden, why):
    bad = [(str(p.relative_to(ROOT)), i) for p in _modules(package) for i in sorted(_imports(p))
           if any(i == f or i.startswith(f + ".") for f in forbidden)]
    assert not bad, f"{why}: {bad}"


def test_nothing_but_the_command_line_imports_the_commands():
    # (tests of a command's output import it: they are the command's own tests)
    users = [str(p.relative_to(ROOT)) for p in _modules("hil") + _modules("benchmarks")
             if "commands" not in p.parts and p.name != "cli.py"
             and any(i == "hil.commands" or i.startswith("hil.commands.") for i in _imports(p))]
    assert not users, users


def test_the_layering_rules_can_fail(tmp_path):
    # the rule's reading of imports, on a module that breaks one
    p = tmp_path / "m.py"
    p.write_text("from hil.run.engine import Run\nimport hil.campaign.scheduler\n")
    assert {"hil.run.engine", "hil.campaign.scheduler"} <= _imports(p)


# -- sizes ------------------------------------------------------------------------------------

def test_hil_is_grouped_and_nothing_in_it_grows_too_large():
    top = sorted(p.name for p in (ROOT / "hil").glob("*.py"))
    assert len(top) <= 10, f"{len(top)} modules at hil/'s top level (at most 10): {top}"
    big = []
    for p in _modules("hil"):
        for n in ast.walk(ast.parse(p.read_text())):
            lines = getattr(n, "end_lineno", 0) - getattr(n, "lineno", 0) + 1
            if isinstance(n, ast.ClassDef) and lines > 300:
                big.append(f"class {p.relative_to(ROOT)}:{n.name} {lines} lines (at most 300)")
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and lines > 80:
                big.append(f"function {p.relative_to(ROOT)}:{n.name} {lines} lines (at most 80)")
    assert not big, big


def test_every_subpackage_says_what_it_may_import():
    for init in sorted((ROOT / "hil").glob("*/__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        assert len(doc) > 80, f"{init.relative_to(ROOT)}: no docstring saying what the package knows"


# -- a check refuses what a run refuses ------------------------------------------------------

IMPROPER = "g_num = [1.0]\ng_den = [1.0, 4.0, 6.0, 4.0, 1.0]\n"     # FFFB's inverse: improper

#: Every refusal of the run path: (id, RunConfig fields). "{tmp}" is replaced by a folder.
REFUSALS = [
    ("limit", dict(limits=["rmse_um <> 1"])),
    ("open-loop-no-drive", dict(controller="open-loop")),
    ("drive-closed-loop", dict(drive="sine:1:0:10")),
    ("external-fault-no-sim", dict(node="external", faults=["3@1.0"])),
    ("firmware-of-an-external-node", dict(node="external", firmware="python")),
    ("list", dict(faults="3@1.0")),
    ("bool", dict(strict_rerun="yes")),
    ("live-url", dict(live="http://viewer:9876")),
    ("sim-address", dict(node="external", sim="nohost", faults=[])),
    ("plant-table", dict(controller="open-loop", drive="sine:1:0:100", plant=5)),
    ("plant-unknown", dict(controller="open-loop", drive="sine:1:0:100", plant={"nope": 1})),
    ("plant-tau", dict(controller="open-loop", drive="sine:1:0:100", plant={"expansion_tau_s": -1})),
    ("plant-list", dict(controller="open-loop", drive="sine:1:0:100", plant={"pi_weights": "x"})),
    ("plant-psi", dict(controller="open-loop", drive="sine:1:0:100", plant={"psi_points": [[1, 2]]})),
    ("plant-consistent", dict(controller="open-loop", drive="sine:1:0:100", plant={"pi_weights": [0.1, 0.2]})),
    ("plant-number", dict(controller="open-loop", drive="sine:1:0:100", plant={"k_m": -1.0})),
    ("model-file", dict(model="{tmp}/missing.toml")),
    ("scheduled-no-psi", dict(observer="scheduled")),
    ("fffb-improper", dict(controller="fffb", model="{tmp}/improper.toml")),
    ("longer-than-max", dict(max_duration_s=1.0)),
    ("reference-range", dict(reference="sine:1:0:1000")),
    ("fault-after-end", dict(faults=["3@100"])),
    ("realtime-in-process-bus", dict(clock="realtime", bus="hil-local")),
    ("realtime-plant", dict(clock="realtime", controller="open-loop", drive="sine:1:0:100",
                            plant={"k_m": 1.6e7})),
    ("realtime-warmup", dict(clock="realtime", controller="open-loop", drive="sine:1:0:100", warmup_s=5.0)),
    # the parsers and generic bounds each settings field is held to
    ("seed", dict(seed=-1)),
    ("choice", dict(controller="lqr")),
    ("temperature", dict(temperature_c=float("nan"))),
    ("bus", dict(bus="nonsense")),
    ("bus-fault", dict(bus_faults=["spill:cmd@1"])),
    ("reference", dict(reference="square:1")),
    ("drive-csv", dict(controller="open-loop", drive="csv:{tmp}/missing.csv")),
    ("duration", dict(duration_s=0.0)),
    ("watchdog", dict(watchdog_periods=300)),
]

#: the run's own modules: every ConfigError raised in them must be reached by a case above
SITES = ("hil/run/settings.py", "hil/run/prepare.py", "hil/run/clocks.py", "hil/run/engine.py",
         "hil/run/control.py", "hil/run/nodes.py", "hil/run/simlink.py", "hil/run/link.py", "hil/run/period.py")
#: raise sites no setting reaches, and why
NOT_SETTINGS = {("hil/run/engine.py", "--out"): "the folder cannot take metrics.json: the disk, not a setting "
                                                 "(a campaign's case folders are its own; tests/test_inputs.py)"}


def _raise_sites() -> dict[tuple[str, int, int], str]:
    sites = {}
    for rel in SITES:
        src = (ROOT / rel).read_text()
        for n in ast.walk(ast.parse(src)):
            if isinstance(n, ast.Raise) and isinstance(n.exc, ast.Call) and \
                    getattr(n.exc.func, "id", None) == "ConfigError":
                sites[(rel, n.lineno, n.end_lineno)] = ast.get_source_segment(src, n)[:90]
    return sites


def _materialise(kw: dict, tmp: Path) -> dict:
    (tmp / "improper.toml").write_text(IMPROPER)
    return json.loads(json.dumps(kw).replace("{tmp}", str(tmp)))


def _run_refusal(cfg: RunConfig):
    """run(cfg)'s ConfigError and the lines of the run's modules it was raised from."""
    from hil.run import run
    files = {str(ROOT / rel): rel for rel in SITES}
    hits = set()

    def local(frame, event, arg):
        if event == "exception" and isinstance(arg[1], ConfigError):
            hits.add((files[frame.f_code.co_filename], frame.f_lineno))
        return local

    def tracer(frame, event, arg):
        return local if frame.f_code.co_filename in files else None
    sys.settrace(tracer)
    try:
        run(cfg)
    except ConfigError as e:
        return e, hits
    finally:
        sys.settrace(None)
    raise AssertionError(f"run() did not refuse {cfg}")


def _campaign_file(kw: dict) -> str | None:
    """The campaign step that asks for the same run, where a campaign can say it."""
    step_key = {"temperature_c": "temperatures", "controller": "controllers", "observer": "observers",
                "seed": "seeds"}
    scalar = {name for name, _t, _d, st in settings() if "run" in st.steps} | {"limits"}
    char = {name for name, _t, _d, st in settings() if "characterize" in st.steps}
    kw = dict(kw)
    if kw.get("controller") == "open-loop" and "drive" in kw and set(kw) - {"controller", "drive"} <= char:
        body = {"kind": "characterize", "temperatures": [23], "drives": [kw.pop("drive")]}
        kw.pop("controller")
        body.update(kw)
    elif set(kw) <= set(step_key) | scalar | {"faults", "bus_faults"} and kw.get("controller") != "open-loop":
        body = {"kind": "run", "temperatures": [23], "controllers": ["mpc"]}
        for k, v in kw.items():
            if k in step_key:
                body[step_key[k]] = [v]
            elif k in ("faults", "bus_faults"):
                body[k] = {"case": v}
            else:
                body[k] = v
    else:
        return None

    def toml(v):
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {toml(x)}" for k, x in v.items()) + " }"
        if isinstance(v, float) and v != v:
            return "nan"
        return json.dumps(v)
    return '[campaign]\nname = "refusals"\n\n[[steps]]\nname = "s"\n' + "".join(f"{k} = {toml(v)}\n"
                                                                            for k, v in body.items())


def test_a_campaign_check_refuses_every_refusal_of_a_run_with_the_same_words(tmp_path, capsys):
    """Every refusal in the run path (each ConfigError its modules raise, found in their
    source) is reached by a case; for each, run() and prepare() refuse with the same
    message naming the field at fault, before anything is written; and where a campaign
    file can ask for that run, ``hil campaign check`` refuses it too, naming the key."""
    sites = _raise_sites()
    reached = set()
    checked_by_campaign = 0
    for name, kw in REFUSALS:
        kw = _materialise(kw, tmp_path)
        out = tmp_path / "runs" / name
        cfg = RunConfig(out=str(out), progress=False, **kw)
        err, hits = _run_refusal(cfg)
        reached |= {s for s in sites for rel, line in hits if s[0] == rel and s[1] <= line <= s[2]}
        with pytest.raises(ConfigError) as again:
            prepare(RunConfig(out=str(out), progress=False, **kw))
        assert str(again.value) == str(err), name
        assert err.field in {n for n, *_ in settings()}, (name, err.field, str(err))
        assert not out.exists(), f"{name}: refused after writing {sorted(out.iterdir())}"
        text = _campaign_file(kw)
        if text is None:
            continue
        p = tmp_path / f"{name}.toml"
        p.write_text(text)
        rc = main(["campaign", "check", str(p)])
        msg = capsys.readouterr().err
        assert rc == 2, (name, text, msg)
        if "case s/" in msg:    # refused by the run's own check: the same words, by key
            assert in_campaign(err) in msg, (name, msg)
        checked_by_campaign += 1
    missed = {s: src for s, src in sites.items()
              if s not in reached and not any(s[0] == f and key in src for f, key in NOT_SETTINGS)}
    assert not missed, f"refusals no case reaches: {missed}"
    assert checked_by_campaign >= 20, checked_by_campaign


def test_the_refusal_walk_sees_a_refusal_the_check_does_not_make(tmp_path, monkeypatch):
    # a refusal added to the run after prepare (as Run used to make several) is caught
    from hil.run import engine
    orig = engine.Run.__init__

    def refusing(self, cfg):
        orig(self, cfg)
        if cfg.seed == 7:
            raise ConfigError("--seed: 7 is refused by the run alone", field="seed")
    monkeypatch.setattr(engine.Run, "__init__", refusing)
    cfg = RunConfig(out=str(tmp_path / "r"), progress=False, seed=7, duration_s=0.2, reference="sine:5:1:5")
    err, _ = _run_refusal(cfg)
    prepare(cfg)         # passes: the walk's comparison of the two (above) would fail
    assert "refused by the run alone" in str(err)


def test_an_options_help_states_the_default_the_setting_has():
    # the option's help is written beside the field; a default it names is the field's
    import re
    checked = 0
    for name, _kind, default, st in settings():
        said = re.search(r"\(default ([-0-9.e]+)[;),]", st.help or "")
        if said is None or not isinstance(default, (int, float)) or isinstance(default, bool):
            continue
        assert float(said.group(1)) == default, (name, st.help, default)
        checked += 1
    assert checked >= 4, checked


def test_the_vcan_tests_are_all_in_the_file_ci_runs_in_the_guest():
    # .ci/run hands the qemu guest tests/test_vcan.py alone (its pytest took 175 s with all of
    # tests/ to collect, 81-109 s with this file: Python runs ~15x slower in the guest), so a
    # vcan test put in another file would silently not run anywhere
    import re
    marked = re.compile(r"^\s*(@pytest\.mark\.vcan|pytestmark\b.*\bmark\.vcan)", re.M)
    elsewhere = [p.name for p in sorted((ROOT / "tests").glob("test_*.py"))
                 if p.name != "test_vcan.py" and marked.search(p.read_text())]
    assert not elsewhere, f"tests marked vcan outside tests/test_vcan.py: {elsewhere}"
    assert "pytestmark = pytest.mark.vcan" in (ROOT / "tests" / "test_vcan.py").read_text()
    assert "-m vcan -p no:cacheprovider tests/test_vcan.py" in (ROOT / ".ci" / "run").read_text()
