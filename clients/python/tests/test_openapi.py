"""The client's models against the server's OpenAPI document: regenerated from the document
a live server serves, they must equal the committed ``flyscan_client/models.py``, so the
two cannot drift apart unnoticed (and the diff says what changed)."""

from __future__ import annotations

import copy
import difflib
import importlib.util
from pathlib import Path

import httpx
import pytest

CLIENT_ROOT = Path(__file__).resolve().parents[1]
MODELS = CLIENT_ROOT / "flyscan_client" / "models.py"


def _generator():
    spec = importlib.util.spec_from_file_location("gen_models", CLIENT_ROOT / "tools" / "gen_models.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def document(server):
    response = httpx.get(server.url + "/openapi.json", timeout=30)
    assert response.status_code == 200
    return response.json()


def test_models_match_the_servers_document(document):
    generated = _generator().generate(document)
    committed = MODELS.read_text()
    if generated != committed:
        diff = "".join(
            difflib.unified_diff(
                committed.splitlines(True),
                generated.splitlines(True),
                "committed models.py",
                "generated from /openapi.json",
            )
        )
        pytest.fail(
            "flyscan_client/models.py disagrees with the server's OpenAPI document; regenerate "
            "it with `python clients/python/tools/gen_models.py --binary target/debug/flyscan` "
            f"(then `python clients/python/tools/gen_api_docs.py`):\n{diff[:8000]}",
            pytrace=False,
        )


def test_every_schema_is_a_model_with_its_properties_and_required_fields(document):
    import dataclasses

    from flyscan_client import models

    schemas = document["components"]["schemas"]
    assert set(models.SCHEMAS) == set(schemas)
    for name, schema in schemas.items():
        cls = models.SCHEMAS[name]
        if "enum" in schema:
            assert [m.value for m in cls] == schema["enum"], name
            continue
        fields = {f.metadata.get("wire", f.name): f for f in dataclasses.fields(cls)}
        assert set(fields) == set(schema.get("properties", {})), name
        required = {
            wire
            for wire, f in fields.items()
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        }
        assert required == set(schema.get("required", [])), name


def test_a_change_to_the_document_changes_the_models(document):
    """The comparison above is only worth something if drift shows: a removed property, a
    new enum value and a field that became optional each change the generated source."""
    gen = _generator()
    base = gen.generate(document)
    removed = copy.deepcopy(document)
    del removed["components"]["schemas"]["Job"]["properties"]["progress"]
    removed["components"]["schemas"]["Job"]["required"].remove("progress")
    extended = copy.deepcopy(document)
    extended["components"]["schemas"]["JobState"]["enum"].append("paused")
    relaxed = copy.deepcopy(document)
    relaxed["components"]["schemas"]["Artifact"]["required"].remove("sha256")
    for variant in (removed, extended, relaxed):
        assert gen.generate(variant) != base
    broken = copy.deepcopy(document)
    broken["components"]["schemas"]["Job"]["properties"]["progress"] = {"type": "mystery"}
    with pytest.raises(gen.SchemaError):
        gen.generate(broken)
