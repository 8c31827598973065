"""The API reference in docs/API.md is generated from the docstrings: it must be current."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

CLIENT_ROOT = Path(__file__).resolve().parents[1]


def test_api_reference_is_up_to_date():
    spec = importlib.util.spec_from_file_location("gen_api_docs", CLIENT_ROOT / "tools" / "gen_api_docs.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    committed = (CLIENT_ROOT / "docs" / "API.md").read_text()
    if module.generate() != committed:
        pytest.fail(
            "docs/API.md is out of date: run `python clients/python/tools/gen_api_docs.py`",
            pytrace=False,
        )


def test_readme_shows_the_example_and_links_the_reference():
    readme = (CLIENT_ROOT / "README.md").read_text()
    assert "examples/bulk_rectify.py" in readme
    assert "docs/API.md" in readme
