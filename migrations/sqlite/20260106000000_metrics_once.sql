-- A worker resends a batch whose answer it never got (the server died after committing it):
-- the points must not be stored twice. One point per lease, key and iteration; duplicates
-- stored before this index existed keep their first copy.
DELETE FROM metrics WHERE id NOT IN (
    SELECT MIN(id) FROM metrics GROUP BY lease_id, key, iteration);
CREATE UNIQUE INDEX metrics_once_per_lease ON metrics (lease_id, key, iteration);
