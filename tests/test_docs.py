"""The documentation: the generated reference pages equal the code, the site builds with
warnings as errors, and the README's quickstart runs as written (on a built workspace)."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from stereourban.cli import app
from stereourban.reference import config_reference, schema_reference

REPO = Path(__file__).resolve().parents[1]


def test_the_reference_pages_are_what_the_code_declares():
    assert (REPO / "docs" / "reference" / "config.md").read_text() == config_reference(), "run `make docs`"
    assert (REPO / "docs" / "reference" / "schema.md").read_text() == schema_reference(), "run `make docs`"
    page = config_reference()
    rows = [line for line in page.splitlines() if line.startswith("| `")]
    assert len(rows) > 100 and not [r for r in rows if r.rstrip().endswith("|  |")], "a key without its meaning"
    assert "| `rig_prior_deg` | `0.01` | > 0 | prior standard deviation" in page
    assert "| `future_xy` | `list<item: float>` | [H, 2] | m | the next H waypoints" in schema_reference()


def test_the_site_builds_with_warnings_as_errors(tmp_path):
    mkdocs = shutil.which("mkdocs", path=str(Path(sys.executable).parent)) or shutil.which("mkdocs")
    if mkdocs is None:
        pytest.fail("mkdocs is not installed: `make install` installs the dev extra")
    r = subprocess.run([mkdocs, "build", "--strict", "--site-dir", str(tmp_path / "site")], cwd=REPO,
                       capture_output=True, text=True, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert r.returncode == 0, r.stdout + r.stderr
    index = (tmp_path / "site" / "reference" / "config" / "index.html").read_text()
    assert "rig_prior_deg" in index
    bench = (tmp_path / "site" / "benchmarks" / "index.html").read_text()
    assert "Rig self-calibration" in bench  # benchmarks/README.md, included as it is


def test_every_link_of_the_readme_exists():
    text = (REPO / "README.md").read_text()
    links = re.findall(r"\]\(([^)#]+)\)", text)
    assert links and all((REPO / link).exists() for link in links if "://" not in link), links


def _quickstart() -> list[list[str]]:
    text = (REPO / "README.md").read_text()
    block = text.split("## Quickstart on the sample", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    return [shlex.split(line.split("#", 1)[0]) for line in block.splitlines() if line.strip()]


def test_the_quickstart_runs_as_written_on_a_built_workspace(built, tmp_path, monkeypatch):
    """Each `stereourban` line of the README's quickstart, with data/sample standing for a built
    workspace (the suite's two-video build; `make stages` itself is what CI's fresh clone runs)."""
    cmds = _quickstart()
    assert cmds[0] == ["make", "stages"]
    ws = tmp_path / "data" / "sample"
    shutil.copytree(built["ws"].root, ws)
    monkeypatch.chdir(tmp_path)
    for cmd in cmds[1:]:
        assert cmd[0] == "stereourban", cmd
        res = CliRunner().invoke(app, cmd[1:])
        assert res.exit_code == 0, (cmd, res.output)
    assert (ws / "report" / "index.html").is_file()
    assert (tmp_path / "data" / "sample-release" / "release.json").is_file()
    assert any((tmp_path / "runs" / "sample").iterdir())
