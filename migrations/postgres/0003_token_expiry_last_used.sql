-- Tokens may expire (`expires_at`, Unix ms; NULL never) and record when they were last used
-- (`last_used_at`, updated at most once a minute per token).
ALTER TABLE tokens ADD COLUMN expires_at BIGINT;
ALTER TABLE tokens ADD COLUMN last_used_at BIGINT;
