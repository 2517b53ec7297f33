-- Issue 13: every fault survived.
-- A lease belongs to the worker it was granted to. Registration hands the worker a key, which
-- it sends with every lease verb; only the key's sha256 is stored, as for tokens. Workers
-- registered before this column have none and must register again.
ALTER TABLE workers ADD COLUMN key_hash TEXT;
CREATE UNIQUE INDEX workers_by_key ON workers (key_hash) WHERE key_hash IS NOT NULL;
-- The training iteration a checkpoint was written at (NULL for rows from before this column):
-- the resume checkpoints of a two-model stage pair up by it, and a resumed attempt takes the
-- best checkpoint as of its resume iteration.
ALTER TABLE checkpoints ADD COLUMN iteration INTEGER;
-- The iteration an attempt continued from; NULL when it started afresh.
ALTER TABLE leases ADD COLUMN resumed_from INTEGER;
-- Points of work an attempt threw away. When an attempt continues from iteration r (or starts
-- afresh), the points that earlier attempts stored past r leave the stage's series for this
-- table, so `metrics` holds one history per stage; they stay readable per lease.
CREATE TABLE discarded_metrics (
    id            INTEGER PRIMARY KEY NOT NULL,
    stage_id      TEXT NOT NULL REFERENCES stages (id),
    lease_id      TEXT NOT NULL REFERENCES leases (id),
    attempt       INTEGER NOT NULL,
    iteration     INTEGER NOT NULL,
    key           TEXT NOT NULL,
    value         REAL NOT NULL,
    received_at   INTEGER,
    -- The lease whose grant discarded them.
    discarded_by  TEXT NOT NULL REFERENCES leases (id)
);
CREATE INDEX discarded_metrics_by_lease ON discarded_metrics (lease_id, key, iteration);
-- N.B. resume rows from before this migration have no iteration, so no attempt continues from
-- them: a stage that was mid-way during the upgrade starts again.
