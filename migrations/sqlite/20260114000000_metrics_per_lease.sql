-- Issue 19: ingestion at fleet scale. A stored point paid for three B-tree inserts: the table
-- (by id), `metrics_series` (stage, key, iteration) and `metrics_once_per_lease` (lease, key,
-- iteration), each with a 36-byte id in it. A point is now one entry of one B-tree, keyed by
-- what makes it unique: (lease, key, iteration) WITHOUT ROWID. Its stage and attempt are its
-- lease's (`leases_by_stage` finds a stage's leases; a stage has a few), and when it arrived is
-- its batch's (`metric_batches`). Points that tie on an iteration across leases are ordered by
-- attempt, which is what the id's arrival order meant.
CREATE INDEX leases_by_stage ON leases (stage_id, attempt);
CREATE TABLE metrics_new (
    lease_id   TEXT NOT NULL,
    key        TEXT NOT NULL,
    iteration  INTEGER NOT NULL,
    value      REAL NOT NULL,
    PRIMARY KEY (lease_id, key, iteration)
) WITHOUT ROWID;
INSERT INTO metrics_new (lease_id, key, iteration, value)
    SELECT lease_id, key, iteration, value FROM metrics;
DROP TABLE metrics;
ALTER TABLE metrics_new RENAME TO metrics;
-- The count of points ever stored (GET /metrics) is kept per lease, not in one `counters` row:
-- on PostgreSQL the batches of different leases are stored at once, and one row would make
-- them queue for its lock. Each stored point is in `metrics` or, once discarded, in
-- `discarded_metrics`.
ALTER TABLE leases ADD COLUMN points_stored INTEGER NOT NULL DEFAULT 0;
UPDATE leases SET points_stored =
    (SELECT COUNT(*) FROM metrics m WHERE m.lease_id = leases.id)
  + (SELECT COUNT(*) FROM discarded_metrics d WHERE d.lease_id = leases.id);
DROP TABLE counters;
