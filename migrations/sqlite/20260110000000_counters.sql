-- Counters kept by the store itself, exact on both engines: `metric_points`, the points ever
-- stored (GET /metrics), read from AUTOINCREMENT's sequence until now. PostgreSQL's sequences
-- use up values on conflicts too, so neither engine reads a sequence for it any more.
CREATE TABLE counters (
    name   TEXT PRIMARY KEY NOT NULL,
    value  INTEGER NOT NULL
);
INSERT INTO counters (name, value)
    SELECT 'metric_points', COALESCE((SELECT seq FROM sqlite_sequence WHERE name = 'metrics'), 0);
