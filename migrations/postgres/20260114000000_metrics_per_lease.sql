-- Issue 19: ingestion at fleet scale (see ../sqlite's migration of the same name). A stored
-- point paid for the heap and three indexes (id, `metrics_series`, `metrics_once_per_lease`);
-- now for the heap and its primary key (lease, key, iteration). Its stage and attempt are its
-- lease's, found by `leases_by_stage`. The table is built again so rows carry no dropped
-- columns.
CREATE INDEX leases_by_stage ON leases (stage_id, attempt);
CREATE TABLE metrics_new (
    lease_id   TEXT COLLATE "C" NOT NULL,
    key        TEXT COLLATE "C" NOT NULL,
    iteration  BIGINT NOT NULL,
    value      DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (lease_id, key, iteration)
);
INSERT INTO metrics_new (lease_id, key, iteration, value)
    SELECT lease_id, key, iteration, value FROM metrics;
DROP TABLE metrics;
ALTER TABLE metrics_new RENAME TO metrics;
ALTER TABLE metrics RENAME CONSTRAINT metrics_new_pkey TO metrics_pkey;
-- The count of points ever stored (GET /metrics) is kept per lease, not in one `counters` row:
-- on PostgreSQL the batches of different leases are stored at once, and one row would make
-- them queue for its lock. Each stored point is in `metrics` or, once discarded, in
-- `discarded_metrics`.
ALTER TABLE leases ADD COLUMN points_stored BIGINT NOT NULL DEFAULT 0;
UPDATE leases SET points_stored =
    (SELECT COUNT(*) FROM metrics m WHERE m.lease_id = leases.id)
  + (SELECT COUNT(*) FROM discarded_metrics d WHERE d.lease_id = leases.id);
DROP TABLE counters;
