-- Stage durations measured by the worker (for /metrics across processes), and archive
-- captures unpacked off the request path: a capture with `archive_upload_id` set and state
-- 'open' is being unpacked; `unpack_lease_until` fences the server that unpacks it.
ALTER TABLE job_stages ADD COLUMN duration_ms BIGINT;
ALTER TABLE captures ADD COLUMN archive_upload_id TEXT;
ALTER TABLE captures ADD COLUMN unpack_lease_until BIGINT;
ALTER TABLE captures ADD COLUMN validate_job_id TEXT;
CREATE INDEX captures_unpacking ON captures (unpack_lease_until) WHERE archive_upload_id IS NOT NULL;
