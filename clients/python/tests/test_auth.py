"""Refusals arrive as exceptions carrying the server's problem document: a viewer token may
read but not upload or submit, an unknown token is unauthorized, and bad job params come
back with their per-field errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from flyscan_client import (
    Client,
    ForbiddenError,
    JobCreate,
    NotFoundError,
    Role,
    UnauthorizedError,
    UnprocessableError,
)


def test_a_viewer_token_is_refused_uploads_and_jobs(server, captures, tmp_path: Path):
    with server.client("viewer") as viewer:
        assert viewer.jobs().jobs is not None  # reading is allowed
        with pytest.raises(ForbiddenError) as refused:
            viewer.upload_capture(captures["north"], state=tmp_path / "state")
        problem = refused.value.problem
        assert problem.status == 403 and problem.code == "forbidden" and problem.detail
        assert not refused.value.retryable
        with pytest.raises(ForbiddenError):
            viewer.submit_many([captures["north"]], state=tmp_path / "state")
        with pytest.raises(ForbiddenError):
            viewer.create_token(Role.UPLOADER)


def test_an_unknown_token_is_unauthorized(server):
    with Client(server.url, "not-a-token") as stranger:
        with pytest.raises(UnauthorizedError) as refused:
            stranger.projects()
    assert refused.value.code == "unauthorized"


def test_bad_params_come_back_per_field(server):
    with server.client("uploader") as client:
        some_capture = "00000000-0000-0000-0000-000000000001"
        with pytest.raises(UnprocessableError) as refused:
            client.create_job(JobCreate(kind="rectify", captures=[some_capture], params={"confg": {}}))
        error = refused.value
        assert error.code == "invalid_params"
        assert [item.path for item in error.errors] == ["params"]
        assert "confg" in error.errors[0].message
        with pytest.raises(UnprocessableError) as refused:
            client.create_job(JobCreate(kind="rectify", captures=[], params={}))
        assert [item.path for item in refused.value.errors] == ["captures"]
        with pytest.raises(NotFoundError):
            client.job("00000000-0000-0000-0000-000000000000")


def test_an_admin_manages_tokens(server):
    with server.client("admin") as admin:
        created = admin.create_token(Role.VIEWER, "notebook")
        assert created.info.role == Role.VIEWER and created.token
        assert created.info.id in {t.id for t in admin.tokens()}
        admin.delete_token(created.info.id)
        with Client(server.url, created.token) as revoked:
            with pytest.raises(UnauthorizedError):
                revoked.projects()
