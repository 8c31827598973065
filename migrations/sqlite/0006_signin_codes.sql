-- One-time sign-in codes of the dashboard, shared by every server on the database: found by
-- a hash of the code (`lookup`), holding the token's secret sealed with a key derived from the
-- code (`sealed`, hex), live until `expires_at` (Unix ms, the store's clock). Gone with the
-- token.
CREATE TABLE signin_codes (
    lookup TEXT PRIMARY KEY,
    token_id TEXT NOT NULL REFERENCES tokens(id) ON DELETE CASCADE,
    sealed TEXT NOT NULL,
    created_at INTEGER NOT NULL,
    expires_at INTEGER NOT NULL
);
CREATE INDEX signin_codes_expiry ON signin_codes (expires_at);
CREATE INDEX signin_codes_token ON signin_codes (token_id, expires_at);
