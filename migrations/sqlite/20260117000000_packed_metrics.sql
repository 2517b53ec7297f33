-- Issue 19: ingestion at fleet scale. A point was a row of its own, and on PostgreSQL that row's
-- heap tuple and primary-key entry bounded ingestion below 200k points/s on two cores whatever
-- the statement looked like. Points now arrive and are kept packed: one row per lease, key and
-- batch, holding that batch's points of the key in ascending iteration order as text
-- "iteration value;iteration value;..." (see `server/src/store/packs.rs`). The same layout on
-- both engines, so each read path exists once. Text, not bytes, so that this migration packs the
-- points already stored in SQL: `quote()` writes a REAL exactly (15 digits when they round-trip,
-- else 21), and the reader parses it with Rust's correctly rounded parser. A rowid table, unlike
-- `metrics` before it: a pack is kilobytes, and a WITHOUT ROWID row that large spills into
-- overflow pages, which SQLite reads whole to compare keys at every step of a search (the chain
-- page took 1.5-2 ms more). Here the keys are in the primary key's own index, the text apart.
CREATE TABLE metric_packs (
    lease_id         TEXT NOT NULL,
    key              TEXT NOT NULL,
    first_iteration  INTEGER NOT NULL,
    last_iteration   INTEGER NOT NULL,
    points           TEXT NOT NULL,
    PRIMARY KEY (lease_id, key, first_iteration)
);
-- A batch looks up the packs it may overlap: those of its lease reaching past its first
-- iteration (normally none; a resent batch finds its own).
CREATE INDEX metric_packs_reach ON metric_packs (lease_id, last_iteration);
INSERT INTO metric_packs (lease_id, key, first_iteration, last_iteration, points)
    SELECT lease_id, key, MIN(iteration), MAX(iteration),
           group_concat(iteration || ' ' || quote(value), ';' ORDER BY iteration)
    FROM metrics GROUP BY lease_id, key;
DROP TABLE metrics;
