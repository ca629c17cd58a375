"""Verdicts as JUnit XML, the report format CI servers read (Jenkins, GitLab, GitHub
actions' test reporters): a run is a test suite with one test case per check; a campaign
is a test suite with one test case per case, failed when its run failed (an error) or its
verdict did (a failure, naming the checks).

Written atomically (a temporary file, then a rename): a CI server never reads half a file."""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path


def _check_text(c: dict) -> str:
    v = c.get("value")
    val = "null" if v is None else (", ".join("null" if x is None else f"{x:g}" for x in v) if isinstance(v, list)
                                    else f"{v:g}" if isinstance(v, (int, float)) else str(v))
    unit = f" {c['unit']}" if c.get("unit") else ""
    extra = f" ({c['error']})" if c.get("error") else ""
    return f"{c['name']}: {val}{unit}, limit {c['op']} {c['limit']:g}{unit}{extra}"


def _write(path: str | Path, suite: ET.Element) -> Path:
    path = Path(path)
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(ET.tostring(root, encoding="utf-8", xml_declaration=True))
    os.replace(tmp, path)
    return path


def run_junit(path: str | Path, m: dict, name: str | None = None) -> Path:
    """One run's verdict: a test case per check, and one for the run itself (an error if
    it did not complete)."""
    r = m.get("run") or {}
    suite_name = name or f"hil run {r.get('name') or r.get('run_id', '')}"
    checks = (m.get("verdict") or {}).get("checks") or []
    wall = (m.get("timing") or {}).get("wall_s") or 0.0
    suite = ET.Element("testsuite", name=suite_name, tests=str(len(checks) + 1),
                       failures=str(sum(not c["passed"] for c in checks)),
                       errors=str(int(m.get("status") != "completed")), time=f"{wall:.3f}")
    case = ET.SubElement(suite, "testcase", classname=suite_name, name="run completed", time=f"{wall:.3f}")
    if m.get("status") != "completed":
        ET.SubElement(case, "error", message=f"run {m.get('status')}: {m.get('error')}")
    for c in checks:
        tc = ET.SubElement(suite, "testcase", classname=suite_name, name=c["name"], time="0")
        if not c["passed"]:
            ET.SubElement(tc, "failure", message=_check_text(c))
        else:
            ET.SubElement(tc, "system-out").text = _check_text(c)
    return _write(path, suite)


def campaign_junit(path: str | Path, campaign: str, cases: list[dict]) -> Path:
    """A campaign's cases: one test case each (results.jsonl entries)."""
    suite = ET.Element("testsuite", name=f"hil campaign {campaign}", tests=str(len(cases)))
    failures = errors = 0
    for c in cases:
        tc = ET.SubElement(suite, "testcase", classname=f"{campaign}.{c.get('step')}", name=str(c.get("id")),
                           time=f"{c.get('wall_s') or 0.0:.3f}")
        v = (c.get("metrics") or {}).get("verdict") or {}
        if c.get("status") != "completed":
            errors += 1
            ET.SubElement(tc, "error", message=f"case {c.get('status')}: {c.get('error')}")
        elif v and not v.get("passed", True):
            failures += 1
            bad = [ch for ch in v.get("checks", []) if not ch["passed"]]
            ET.SubElement(tc, "failure", message="; ".join(_check_text(ch) for ch in bad) or "verdict failed")
    suite.set("failures", str(failures))
    suite.set("errors", str(errors))
    return _write(path, suite)
