"""The documentation site: the flag page is generated from the code and current, and the site builds strict (a
broken link or a missing page fails it)."""
import dataclasses
import importlib.util
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "docs"))
import hooks  # noqa: E402  (docs/hooks.py, the mkdocs hooks)

SCRIPTS = sorted(ROOT.glob("*_continuous_action.py"))
mkdocs = pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]'): no site build")


def load(path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_flag_page_is_current():
    """Test that docs/flags.md is what docs/hooks.py generates from the code today (rerun it after adding a flag)."""
    assert (ROOT / "docs" / "flags.md").read_text() == hooks.flags_page()


@pytest.mark.parametrize("path", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_every_flag_of_every_script_is_on_the_page(path):
    """Test, against the dataclass tyro parses (not the source the page is made from), that every field of the
    script's Args, inherited ones included, is a flag on the page with its docstring's first words."""
    page = hooks.flags_page()
    args = load(path).Args
    for field in dataclasses.fields(args):
        assert f"`--{field.name.replace('_', '-')}" in page, field.name
    own = hooks.dataclass_fields(path, "Args")
    section = page.split(f"## `{path.name}`")[1].split("\n## ")[0]
    for name, _, doc, _ in own:
        assert doc and " ".join(doc.split()[:4]) in section, name


def build(root, site):
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(root / "mkdocs.yml"),
                           "-d", str(site)], capture_output=True, text=True, timeout=300,
                          env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"})


def test_site_builds_strict_with_the_reports(tmp_path):
    """Test that mkdocs builds the site in strict mode, every page of the nav and the committed reports in it."""
    proc = build(ROOT, tmp_path / "site")
    assert proc.returncode == 0, proc.stderr[-3000:]
    for page in ("flags", "dosac", "confounders", "results", "testing"):
        assert (tmp_path / "site" / page / "index.html").is_file(), page
    assert (tmp_path / "site" / "results" / "confounded_lq" / "report" / "index.html").is_file()
    assert (tmp_path / "site" / "results" / "confounded_lq" / "lq_lambda.png").is_file()
    assert "--history" in (tmp_path / "site" / "flags" / "index.html").read_text()


def copy_project(dest):
    shutil.copytree(ROOT, dest, ignore=shutil.ignore_patterns(".git", ".venv", ".ci-venv", "runs", "site", "mutants",
                                                              "__pycache__", "*.egg-info"))


@pytest.mark.parametrize("change", ["link", "anchor", "flag"])
def test_broken_link_anchor_or_stale_flags_fail_the_build(change, tmp_path):
    """Test that the strict build fails on a link to a missing page, on a missing anchor, and on a flag page that
    no longer matches the scripts."""
    root = tmp_path / "project"
    copy_project(root)
    if change == "flag":
        (root / "docs" / "flags.md").write_text(hooks.flags_page().replace("--history", "--histories"))
    else:
        target = "no_such_page.md" if change == "link" else "dosac.md#no-such-heading"
        with open(root / "docs" / "index.md", "a") as f:
            f.write(f"\nSee [this]({target}).\n")
    proc = build(root, tmp_path / "site")
    assert proc.returncode != 0
    assert {"link": "no_such_page.md", "anchor": "no-such-heading", "flag": "out of date"}[change] in proc.stderr
