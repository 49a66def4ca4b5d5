"""The documentation site builds with ``mkdocs build --strict`` (``make docs``), offline."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _mkdocs_missing() -> str | None:
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        try:
            __import__(module)
        except ImportError:
            return module
    return None


@pytest.mark.skipif(
    _mkdocs_missing() is not None,
    reason=f'the docs extra is not installed (no {_mkdocs_missing()}): pip install -e ".[docs]"',
)
def test_site_builds_strict(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    # the home page is the README, with its docs/ links made relative to the site
    home = (site / "index.html").read_text(encoding="utf-8")
    assert 'href="tutorial/"' in home and 'href="docs/' not in home
    # the API reference is generated: a signature and a numpy "Parameters" table
    learn = (site / "api" / "learn" / "index.html").read_text(encoding="utf-8")
    assert 'id="lsdtorch.learn.fit.fit"' in learn and 'id="lsdtorch.learn.FitConfig"' in learn
    assert "Parameters:" in learn
    # Sphinx roles became cross-references, none is left as text
    assert 'href="../exceptions/#lsdtorch.exceptions.DataError"' in learn
    for page in (site / "api").rglob("index.html"):
        text = page.read_text(encoding="utf-8")
        assert ":class:" not in text and ":func:" not in text, page
    for figure in (ROOT / "docs" / "figures").glob("*.png"):
        assert (site / "figures" / figure.name).is_file()
    shutil.rmtree(site)
