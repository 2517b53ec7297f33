-- Issue 19: ingestion at fleet scale (see ../sqlite's migration of the same name). A point was a
-- row of its own: its heap tuple and primary-key entry bounded ingestion below 200k points/s on
-- two cores (pgbench alone, with no server, reached 134-152k rows/s into this table's shape).
-- Points are now kept packed, one row per lease, key and batch, as text
-- "iteration value;iteration value;..." in ascending iteration order. A float8's text is exact
-- when extra_float_digits > 0 (shortest round-trip output, PostgreSQL 12 and later).
SET LOCAL extra_float_digits = 1;
CREATE TABLE metric_packs (
    lease_id         TEXT COLLATE "C" NOT NULL,
    key              TEXT COLLATE "C" NOT NULL,
    first_iteration  BIGINT NOT NULL,
    last_iteration   BIGINT NOT NULL,
    points           TEXT NOT NULL,
    PRIMARY KEY (lease_id, key, first_iteration)
);
-- A batch looks up the packs it may overlap: those of its lease reaching past its first
-- iteration (normally none; a resent batch finds its own).
CREATE INDEX metric_packs_reach ON metric_packs (lease_id, last_iteration);
INSERT INTO metric_packs (lease_id, key, first_iteration, last_iteration, points)
    SELECT lease_id, key, MIN(iteration), MAX(iteration),
           string_agg(iteration::text || ' ' || value::text, ';' ORDER BY iteration)
    FROM metrics GROUP BY lease_id, key;
DROP TABLE metrics;
