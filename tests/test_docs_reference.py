"""The generated reference pages (docs/hooks.py) cover the code and agree with its validation:
every scenario field is documented (adding one without documenting it fails here), every
documented allowed / refused value is accepted / refused by lmms.scenario.validate, every
command-line flag is listed, and the MkDocs site is wired to fill them (and builds, where
MkDocs is installed)."""

from __future__ import annotations

import dataclasses
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lmms import scenario as S

ROOT = Path(__file__).resolve().parents[1]


def _load_hooks():
    """docs/hooks.py (the generator of the reference pages), loaded by path as MkDocs does."""
    spec = importlib.util.spec_from_file_location("lmms_docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


docgen = _load_hooks()


def _all_keys() -> set[str]:
    keys = set()
    for name, cls in docgen.section_classes().items():
        if name == "schedule":
            continue
        keys |= {f"{name}.{f.name}" for f in dataclasses.fields(cls)}
    for action, cls in docgen.event_classes().items():
        for f in dataclasses.fields(cls):
            keys.add("schedule.events.time" if f.name == "time"
                     else f"schedule.events.{action}.{f.name}")
    return keys


def test_every_scenario_field_is_documented():
    """Each field of each section and event has a unit/allowed entry and a meaning (a ``#:``
    comment in lmms/scenario.py, or FieldDoc.meaning for events)."""
    rows = docgen.all_rows()
    undocumented = [r["key"] for r in rows if r["doc"] is None]
    assert not undocumented, f"add these to docs/hooks.py FIELDS: {undocumented}"
    no_meaning = [r["key"] for r in rows if not r["meaning"].strip()]
    assert not no_meaning, f"give these a #: comment in lmms/scenario.py: {no_meaning}"
    no_allowed = [r["key"] for r in rows if not r["allowed"].strip()]
    assert not no_allowed, f"say what these allow in docs/hooks.py FIELDS: {no_allowed}"
    assert {r["key"] for r in rows} == _all_keys()


def test_no_documentation_for_fields_that_do_not_exist():
    stale = set(docgen.FIELDS) - _all_keys()
    assert not stale, f"docs/hooks.py FIELDS documents fields the scenario lacks: {stale}"


def test_sections_listed_are_the_scenario_sections():
    assert set(docgen.SECTIONS) | {"schedule"} == set(docgen.section_classes())


def test_an_undocumented_field_is_caught(monkeypatch):
    """The check above works: a new dataclass field without an entry shows up undocumented."""
    @dataclasses.dataclass
    class Extra:
        #: A field someone added.
        new_field: float = 1.0

    monkeypatch.setattr(docgen, "section_classes", lambda: {"extra": Extra})
    rows = docgen.all_rows()
    assert [r["key"] for r in rows if r["doc"] is None] == ["extra.new_field"]
    assert "**undocumented**" in "\n".join(docgen._table(docgen.field_rows("extra", Extra)))


def _samples():
    for key, doc in docgen.FIELDS.items():
        if key.startswith("schedule."):
            continue
        for value in doc.ok:
            yield pytest.param(key, value, True, doc.context, id=f"{key}={value!r} ok")
        for value in doc.bad:
            yield pytest.param(key, value, False, doc.context, id=f"{key}={value!r} refused")


def _set(sc: S.Scenario, key: str, value) -> None:
    section, name = key.split(".")
    setattr(getattr(sc, section), name, value)


@pytest.mark.parametrize(("key", "value", "accepted", "context"), list(_samples()))
def test_documented_values_agree_with_validation(key, value, accepted, context):
    sc = S.Scenario.paper()
    for k, v in context.items():
        _set(sc, k, v)
    _set(sc, key, value)
    if accepted:
        S.validate(sc)
    else:
        with pytest.raises(S.ScenarioError):
            S.validate(sc)


def test_choices_come_from_the_code():
    for key, values in {"sensors.camera_occlusion": S.CAMERA_OCCLUSIONS,
                        "sensors.camera_falloff": S.CAMERA_FALLOFFS,
                        "run.backend": S.BACKENDS, "run.driver": S.DRIVERS,
                        "schedule.events.fail.mode": S.FAIL_MODES}.items():
        text = docgen._allowed(docgen.FIELDS[key])
        assert all(f'`"{v}"`' in text for v in values), key


def test_scenario_page_lists_every_field_with_its_default():
    page = docgen.scenario_reference()
    for name, cls in docgen.section_classes().items():
        if name == "schedule":
            continue
        assert f"## `[{name}]`" in page
        for f in dataclasses.fields(cls):
            default = docgen._toml(docgen._default(f))
            assert f"| `{f.name}` | " in page and f" | {default} | " in page, f"{name}.{f.name}"
    for action in S.EVENT_ACTIONS.values():
        assert f"### `{action} = " in page
    assert "**undocumented**" not in page


def test_cli_page_lists_every_subcommand_and_flag():
    page = docgen.cli_reference()
    for name, p in docgen.subparsers().items():
        section = page.split(f"## `lmms {name}`")[1].split("\n## ")[0]
        for a in p._actions:
            for flag in a.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}`" in section, f"lmms {name} {flag}"


def test_markers_are_filled():
    for page, marker in [("reference/scenario.md", "<!-- lmms:scenario-fields -->"),
                         ("reference/cli.md", "<!-- lmms:cli -->")]:
        text = (ROOT / "docs" / page).read_text(encoding="utf-8")
        assert marker in text
        filled = docgen.fill(text)
        assert marker not in filled and len(filled) > len(text) + 1000


def test_docgen_main_prints_pages(capsys):
    assert docgen.main(["scenario"]) == 0
    assert "camera_occlusion" in capsys.readouterr().out
    assert docgen.main(["bogus"]) == 2


def test_nav_lists_every_page():
    """Every Markdown page of docs/ is in mkdocs.yml's nav, and every nav entry exists."""
    text = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    nav = set(re.findall(r":\s*(\S+\.md)\s*$", text, flags=re.M))
    pages = {str(p.relative_to(ROOT / "docs")) for p in (ROOT / "docs").rglob("*.md")}
    assert nav <= pages, f"nav entries without a page: {nav - pages}"
    assert pages <= nav, f"pages missing from the nav (mkdocs.yml): {pages - nav}"
    assert "docs/hooks.py" in text and "font: false" in text


def test_hook_fills_pages():
    """The function MkDocs calls on every page fills the markers and leaves other pages alone."""
    text = (ROOT / "docs" / "reference" / "cli.md").read_text(encoding="utf-8")
    assert "## `lmms scale`" in docgen.on_page_markdown(text, None, None, None)
    assert docgen.on_page_markdown("# plain\n", None, None, None) == "# plain\n"


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None,
                    reason='MkDocs is not installed (pip install -e ".[docs]")')
def test_site_builds_strict(tmp_path):
    """From no API source tree, as on a fresh clone (docs/hooks.py lays it out at load)."""
    import shutil

    shutil.rmtree(ROOT / "build" / "api-src", ignore_errors=True)
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q",
                           "-d", str(tmp_path / "site")], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    html = (tmp_path / "site" / "reference" / "scenario" / "index.html").read_text()
    assert "camera_occlusion" in html and "lmms:scenario-fields" not in html
