-- Finished jobs whose per-attempt objects the retention sweep removed (a retry clears it).
ALTER TABLE jobs ADD COLUMN swept_at BIGINT;
