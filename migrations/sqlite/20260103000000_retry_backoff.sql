-- A chain's `[retry] backoff_seconds`, per stage (NULL: the server's --retry-backoff-seconds).
ALTER TABLE stages ADD COLUMN backoff_ms INTEGER;
