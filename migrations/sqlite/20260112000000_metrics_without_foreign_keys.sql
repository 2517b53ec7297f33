-- Issue 19: ingestion at fleet scale. A stored metric point paid for two foreign-key lookups
-- (its stage and its lease) that can never fail: every batch is written by the lease fence
-- (server/src/store/fence.rs), which finds the lease current, and of that stage, in the same
-- write transaction, and stages and leases are never deleted. Without them PostgreSQL stores
-- points 60 % faster. SQLite cannot drop a constraint: the table is built again, ids kept.
CREATE TABLE metrics_new (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    stage_id     TEXT NOT NULL,
    lease_id     TEXT NOT NULL,
    attempt      INTEGER NOT NULL,
    iteration    INTEGER NOT NULL,
    key          TEXT NOT NULL,
    value        REAL NOT NULL,
    received_at  INTEGER
);
INSERT INTO metrics_new (id, stage_id, lease_id, attempt, iteration, key, value, received_at)
    SELECT id, stage_id, lease_id, attempt, iteration, key, value, received_at FROM metrics;
DROP TABLE metrics;
ALTER TABLE metrics_new RENAME TO metrics;
CREATE INDEX metrics_series ON metrics (stage_id, key, iteration);
CREATE UNIQUE INDEX metrics_once_per_lease ON metrics (lease_id, key, iteration);
