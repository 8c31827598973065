"""The client's pieces without a server: protocol encoding, the event-stream parser, model
conversion, problem documents, safe paths, and that the blocking client mirrors the async
one method for method."""

from __future__ import annotations

import datetime as dt
import inspect
import json
from pathlib import Path

import pytest

import flyscan_client
from flyscan_client import _codec, _files, _protocol
from flyscan_client.models import (
    AlignRoute,
    AlignSettings,
    Job,
    JobState,
    Problem,
    RectifyParams,
    SurveyParams,
)


def test_metadata_and_checksum_headers_match_the_rust_side():
    # The same vectors as api/src/tus.rs.
    assert (
        _protocol.encode_metadata([("filename", "scan.e57"), ("is_confidential", "")])
        == "filename c2Nhbi5lNTc=,is_confidential"
    )
    assert _protocol.checksum_header(b"") == "sha256 47DEQpj8HBSa+/TImW+5JCeuQeRkm5NMpJWZG3hSuFU="
    assert _protocol.upload_id_from_location("/v1/uploads/abc") == "abc"
    with pytest.raises(flyscan_client.ProtocolError):
        _protocol.upload_id_from_location(None)
    with pytest.raises(flyscan_client.ProtocolError):
        _protocol.parse_offset({"Upload-Offset": "-3"})


def test_events_split_across_chunks_parse_whole():
    parser = _protocol.SSEParser()
    events = parser.feed(b": keep-alive\n\nevent: job\nda")
    assert events == []
    events = parser.feed(b'ta: {"a":1}\nid: 7\n\ndata: line1\r\ndata: line2\r\n\r\n')
    assert [(e.event, e.data, e.id) for e in events] == [
        ("job", '{"a":1}', "7"),
        ("message", "line1\nline2", None),
    ]


def test_an_oversized_event_is_refused():
    parser = _protocol.SSEParser()
    with pytest.raises(flyscan_client.ProtocolError):
        parser.feed(b"data: " + b"x" * (parser.MAX_EVENT_BYTES + 1))


def test_timestamps_with_nanoseconds_and_offsets_parse():
    at = _codec.parse_datetime("2026-12-20T19:36:02.123456789Z")
    assert at == dt.datetime(2026, 12, 20, 19, 36, 2, 123456, dt.timezone.utc)
    east = _codec.parse_datetime("2026-12-20T21:36:02+02:00")
    assert east == dt.datetime(2026, 12, 20, 19, 36, 2, tzinfo=dt.timezone.utc)
    assert _codec.format_datetime(at) == "2026-12-20T19:36:02.123456Z"
    with pytest.raises(ValueError):
        _codec.parse_datetime("yesterday")


def _job_json(**overrides):
    job = {
        "id": "0190a0a0-0000-7000-8000-000000000001",
        "project_id": "0190a0a0-0000-7000-8000-000000000002",
        "kind": "rectify",
        "state": "failed",
        "captures": ["0190a0a0-0000-7000-8000-000000000003"],
        "params": {"captures": ["0190a0a0-0000-7000-8000-000000000003"]},
        "stages": [],
        "progress": 0.5,
        "attempts": 1,
        "max_attempts": 3,
        "cancel_requested": False,
        "last_error": {
            "code": "no_solution",
            "reason": "too_few_solved_frames",
            "message": "motion: no solution (too_few_solved_frames): only 2 of 80 frames",
            "retryable": False,
        },
        "log_lines": 4,
        "created_at": "2026-12-20T19:36:02.1Z",
        "scheduled_at": "2026-12-20T19:36:02.1Z",
        "updated_at": "2026-12-20T19:36:03Z",
        "a_field_from_a_newer_server": 1,
    }
    job.update(overrides)
    return job


def test_models_decode_typed_and_tolerate_a_newer_server():
    job = _codec.from_json(Job, _job_json())
    assert job.state is JobState.FAILED
    assert job.last_error is not None and job.last_error.code == "no_solution"
    assert job.last_error.reason == "too_few_solved_frames"
    assert job.created_at.tzinfo is not None
    assert job.stage is None and job.result is None
    unknown = _codec.from_json(Job, _job_json(state="paused"))
    assert unknown.state == "paused"  # kept readable rather than refused
    with pytest.raises(ValueError, match="progress"):
        _codec.from_json(Job, _job_json(progress="half"))
    missing = _job_json()
    del missing["kind"]
    with pytest.raises(ValueError, match="kind"):
        _codec.from_json(Job, missing)


def test_params_encode_without_unset_fields():
    assert _codec.to_json(RectifyParams(baselines=True)) == {"baselines": True, "captures": []}
    survey = SurveyParams(align=AlignSettings(voxel=0.05, route=AlignRoute.GEOMETRIC))
    assert _codec.to_json(survey)["align"] == {"voxel": 0.05, "route": "geometric"}
    assert flyscan_client.PARAMS_KINDS[SurveyParams] == "survey"


def test_problem_documents_become_typed_errors_with_their_field_errors():
    body = {
        "type": "about:blank",
        "title": "Unprocessable Entity",
        "status": 422,
        "detail": "the params do not fit a rectify job",
        "code": "invalid_params",
        "retryable": False,
        "errors": [{"path": "params", "message": "unknown field `confg`"}],
    }
    error = _protocol.error_from_response(
        422, {"content-type": "application/problem+json"}, json.dumps(body).encode()
    )
    assert isinstance(error, flyscan_client.UnprocessableError)
    assert error.code == "invalid_params" and error.errors[0].path == "params"
    assert "confg" in str(error) and not error.retryable
    assert isinstance(error.problem, Problem)
    proxy = _protocol.error_from_response(502, {"content-type": "text/html"}, b"<h1>Bad gateway</h1>")
    assert isinstance(proxy, flyscan_client.HTTPStatusError) and proxy.retryable


def test_artifact_names_cannot_leave_the_output_folder(tmp_path: Path):
    assert _files.safe_join(tmp_path, "report/trajectory.svg") == tmp_path / "report" / "trajectory.svg"
    for name in ["../x", "/etc/passwd", "a/../../x", "c:x", "a\\b", ""]:
        with pytest.raises(flyscan_client.ProtocolError):
            _files.safe_join(tmp_path, name)


def test_capture_folders_list_without_hidden_files(tmp_path: Path):
    (tmp_path / "frames").mkdir()
    (tmp_path / "rig.json").write_text("{}")
    (tmp_path / "frames" / "000000.jpg").write_bytes(b"jpg")
    (tmp_path / ".DS_Store").write_bytes(b"x")
    (tmp_path / ".git").mkdir()
    (tmp_path / ".git" / "HEAD").write_text("x")
    listed = [(path, size) for path, size, _ in _files.list_capture_files(tmp_path)]
    assert listed == [("frames/000000.jpg", 3), ("rig.json", 2)]
    archive = tmp_path / "site-3.tar.gz"
    archive.write_bytes(b"")
    assert _files.capture_name(archive) == "site-3"


def test_job_keys_are_stable_per_capture_kind_and_params():
    a = flyscan_client.job_idempotency_key("rectify", "c1", {"baselines": True})
    assert a == flyscan_client.job_idempotency_key("rectify", "c1", {"baselines": True})
    assert a != flyscan_client.job_idempotency_key("rectify", "c2", {"baselines": True})
    assert a != flyscan_client.job_idempotency_key("rectify", "c1", {})
    assert len(a) <= 200  # the server's bound on Idempotency-Key


def test_the_blocking_client_has_every_async_operation():
    def public(cls):
        return {
            name
            for name, member in vars(cls).items()
            if not name.startswith("_") and callable(member)
        }

    missing = public(flyscan_client.AsyncClient) - public(flyscan_client.Client) - {"aclose"}
    assert not missing, f"Client lacks {sorted(missing)}"
    for name in public(flyscan_client.AsyncClient) - {"aclose"}:
        sync = getattr(flyscan_client.Client, name)
        async_sig = inspect.signature(getattr(flyscan_client.AsyncClient, name))
        assert inspect.signature(sync).parameters == async_sig.parameters, name
        assert sync.__doc__ == getattr(flyscan_client.AsyncClient, name).__doc__
