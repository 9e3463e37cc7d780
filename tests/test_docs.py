"""The documentation builds without a broken link or reference, and its references are complete.

`mkdocs build --strict` fails on a link to a missing page or anchor and on an API reference
(mkdocstrings) that no longer resolves; the TOML reference must name every scene and solver
key, so that a new setting cannot go undocumented.
"""
import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import jslug

ROOT = Path(__file__).resolve().parent.parent


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, f"mkdocs build --strict failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert (tmp_path / "site" / "reference" / "api" / "index.html").is_file()


def _documented_keys(*pages) -> set:
    text = "\n".join((ROOT / "docs" / p).read_text() for p in pages)
    return set(re.findall(r"`([a-z_][a-z0-9_]*)`", text, flags=re.I))


def test_toml_reference_names_every_key():
    keys = _documented_keys("guide/scenes.md", "guide/solver.md")
    missing = {f"scene.{f.name}" for f in dataclasses.fields(jslug.Scene) if f.name not in keys | {"solver", "conduit", "blocks"}}
    missing |= {f"solver.{f.name}" for f in dataclasses.fields(jslug.Solver) if f.name not in keys}
    missing |= {f"blocks.{f.name}" for f in dataclasses.fields(jslug.Block) if f.name not in keys}
    assert not missing, f"keys missing from docs/guide/scenes.md or docs/guide/solver.md: {sorted(missing)}"


def test_effects_page_names_every_effect():
    from jslug.effects.registry import KNOWN_EFFECTS
    keys = _documented_keys("guide/effects.md")
    assert set(KNOWN_EFFECTS) <= keys, sorted(set(KNOWN_EFFECTS) - keys)


def test_readme_is_short_and_docs_stand_alone():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 150
    texts = [readme] + [p.read_text() for p in (ROOT / "docs").rglob("*.md") if "results" not in p.parts]
    texts += [p.read_text() for p in (ROOT / "jslug").rglob("*.py")]
    assert not [t for t in texts if "shared/" in t or "PHYSICS.md" in t], "docs or code point outside the project"
