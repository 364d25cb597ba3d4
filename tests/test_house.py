"""The house rules that a reader relies on, checked: small modules, packages instead of prefix families, an agent
made by composition, the old import paths deprecated but working, and ``offboard --version``."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import warnings
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 450


def test_no_module_over_450_lines():
    sizes = {p: len(p.read_text(encoding="utf-8").splitlines())
             for pkg in ("offboard", "sim", "sets") for p in (ROOT / pkg).rglob("*.py")}
    long = sorted(f"{p.relative_to(ROOT)}: {n} lines" for p, n in sizes.items() if n > MAX_LINES)
    assert not long, f"split by concern (not at a line count): {long}"


def test_no_flat_prefix_family_in_a_folder():
    """Three or more modules of one folder named PREFIX_*.py is a package waiting to be made."""
    families = []
    for pkg in ("offboard", "sim", "sets"):
        for folder in [ROOT / pkg, *(p for p in (ROOT / pkg).rglob("*") if p.is_dir())]:
            stems = [p.stem.lstrip("_") for p in folder.glob("*.py")]
            prefixes = Counter(s.split("_")[0] for s in stems if "_" in s)
            families += [f"{folder.relative_to(ROOT)}/{k}_*: {n}" for k, n in prefixes.items() if n >= 3]
    assert not families, families


def test_the_agent_is_made_by_composition():
    """No class of offboard/agent/ inherits from another of the project's classes (no mixins); only Protocols."""
    inherited = []
    for path in (ROOT / "offboard" / "agent").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                bases = [ast.unparse(b) for b in node.bases]
                inherited += [f"{path.name}: {node.name}({b})" for b in bases if b not in ("Protocol",)]
    assert not inherited, inherited


def test_the_public_agent_api_is_importable_from_the_package():
    from offboard.agent import (  # noqa: F401
        COMMANDING_PHASES,
        Agent,
        AgentConfig,
        FlightRefused,
        FlightReport,
        Mission,
        Record,
        State,
        TubeMission,
        default_reference_ned,
        outcome_line,
    )


@pytest.mark.parametrize("old, new", [("offboard.agent_config", "offboard.agent.config"),
                                      ("offboard.agent_report", "offboard.agent.report"),
                                      ("offboard.link_transport", "offboard.link.transport"),
                                      ("offboard.montecarlo_stats", "offboard.montecarlo.stats"),
                                      ("offboard.simproc", "offboard.processes.simulator")])
def test_an_old_import_path_works_for_one_release_with_a_deprecation_warning(old, new):
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert mod is importlib.import_module(new)
    assert any(issubclass(w.category, DeprecationWarning) and old in str(w.message) and new in str(w.message)
               for w in caught), [str(w.message) for w in caught]


def test_every_old_path_names_a_module_that_exists():
    from offboard._deprecated import OLD_PATHS

    for new in OLD_PATHS.values():
        importlib.import_module(new)


def test_offboard_version_prints_the_installed_version():
    from importlib.metadata import version

    out = subprocess.run([sys.executable, "-m", "offboard", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"offboard (tubeflight) {version('tubeflight')}"


def test_every_package_says_its_job_what_it_may_import_and_what_imports_it():
    missing = []
    for init in sorted((ROOT / "offboard").rglob("__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8"))) or ""
        if init.parent.name in ("offboard", "commands"):
            continue  # the root (its docstring maps the packages) and the CLI's registry
        if "May import" not in doc or "Imported by" not in doc:
            missing.append(str(init.relative_to(ROOT)))
    assert not missing, missing
