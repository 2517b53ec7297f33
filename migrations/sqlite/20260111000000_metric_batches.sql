-- Issue 19: ingestion at fleet scale. A lease's latest iteration and its recent rate (the
-- dashboard's progress and ETA) were read from an index of `metrics` by (lease, time), which
-- every stored point paid for: one B-tree insert of four per point. They come from one row per
-- stored batch instead.
CREATE TABLE metric_batches (
    id             INTEGER PRIMARY KEY NOT NULL,
    lease_id       TEXT NOT NULL REFERENCES leases (id),
    received_at    INTEGER NOT NULL,
    min_iteration  INTEGER NOT NULL,
    max_iteration  INTEGER NOT NULL
);
CREATE INDEX metric_batches_by_lease ON metric_batches (lease_id, received_at, max_iteration);
-- The batches of points stored so far, as far as they can be told apart: by the time stored.
INSERT INTO metric_batches (lease_id, received_at, min_iteration, max_iteration)
    SELECT lease_id, received_at, MIN(iteration), MAX(iteration) FROM metrics
    WHERE received_at IS NOT NULL GROUP BY lease_id, received_at;
DROP INDEX metrics_by_lease;
