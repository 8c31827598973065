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
SELECT j.id, 'capture', e #>> '{}' FROM jobs j,
    jsonb_array_elements(CASE WHEN jsonb_typeof(j.params::jsonb -> 'captures') = 'array'
        THEN j.params::jsonb -> 'captures' ELSE '[]'::jsonb END) e
WHERE jsonb_typeof(e) = 'string' AND length(e #>> '{}') = 36
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT id, 'capture', params::jsonb ->> 'capture_id' FROM jobs
WHERE kind = 'validate' AND jsonb_typeof(params::jsonb -> 'capture_id') = 'string'
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT id, 'capture', params::jsonb ->> 'reference' FROM jobs
WHERE kind = 'evaluate' AND jsonb_typeof(params::jsonb -> 'reference') = 'string'
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT id, 'job', params::jsonb ->> 'job' FROM jobs
WHERE kind = 'evaluate' AND jsonb_typeof(params::jsonb -> 'job') = 'string'
ON CONFLICT DO NOTHING;
INSERT INTO job_inputs (job_id, input_kind, input_id)
SELECT j.id, 'job', e #>> '{}' FROM jobs j,
    jsonb_array_elements(CASE WHEN jsonb_typeof(j.params::jsonb -> 'jobs') = 'array'
        THEN j.params::jsonb -> 'jobs' ELSE '[]'::jsonb END) e
WHERE j.kind = 'align' AND jsonb_typeof(e) = 'string'
ON CONFLICT DO NOTHING;

-- An object (or every object under a prefix, or a multipart upload to abort) to delete.
-- Written in the transaction that forgets its record; the row goes once the delete succeeded.
CREATE TABLE object_deletes (
    kind TEXT NOT NULL CHECK (kind IN ('object', 'prefix', 'multipart')),
    object_key TEXT NOT NULL,
    multipart_id TEXT NOT NULL DEFAULT '',
    attempts INTEGER NOT NULL DEFAULT 0,
    last_error TEXT,
    created_at BIGINT NOT NULL,
    next_at BIGINT NOT NULL,
    PRIMARY KEY (kind, object_key, multipart_id)
);
CREATE INDEX object_deletes_due ON object_deletes (next_at);
