-- What each job reads, as rows (a capture or job is in use while an unfinished job names it
-- here), and objects whose records are gone but which are not deleted yet (retried by the
-- maintenance until they go).
CREATE TABLE job_inputs (
    job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    input_kind TEXT NOT NULL CHECK (input_kind IN ('capture', 'job')),
    input_id TEXT NOT NULL,
    PRIMARY KEY (job_id, input_kind, input_id)
);
CREATE INDEX job_inputs_input ON job_inputs (input_id, input_kind);

-- Existing jobs: the captures list of every job, a validate's older capture_id, an evaluate's
-- reference capture and job, an align's jobs (what JobInputs::of_stored reads).
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT j.id, 'capture', e.value FROM jobs j, json_each(j.params, '$.captures') e
WHERE json_type(j.params, '$.captures') = 'array' AND e.type = 'text' AND length(e.value) = 36
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT id, 'capture', json_extract(params, '$.capture_id') FROM jobs
WHERE kind = 'validate' AND json_type(params, '$.capture_id') = 'text'
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT id, 'capture', json_extract(params, '$.reference') FROM jobs
WHERE kind = 'evaluate' AND json_type(params, '$.reference') = 'text'
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT id, 'job', json_extract(params, '$.job') FROM jobs
WHERE kind = 'evaluate' AND json_type(params, '$.job') = 'text'
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT j.id, 'job', e.value FROM jobs j, json_each(j.params, '$.jobs') e
WHERE j.kind = 'align' AND json_type(j.params, '$.jobs') = 'array' AND e.type = 'text'
ON CONFLICT DO NOTHING;

-- An object (or every object under a prefix, or a multipart upload to abort) to delete.
-- Written in the transaction that forgets its record; the row goes once the delete succeeded.
CREATE TABLE object_deletes (
    kind TEXT NOT NULL CHECK (kind IN ('object', 'prefix', 'multipart')),
    object_key TEXT NOT NULL,
    multipart_id TEXT NOT NULL DEFAULT '',
    attempts INTEGER NOT NULL DEFAULT 0,
    last_error TEXT,
    created_at INTEGER NOT NULL,
    next_at INTEGER NOT NULL,
    PRIMARY KEY (kind, object_key, multipart_id)
);
CREATE INDEX object_deletes_due ON object_deletes (next_at);
