-- The dashboard (issue 7). When the server stored each metric point, in ms since the epoch
-- (NULL for points stored before this column existed): iterations per second and ETAs come
-- from it, since workers send points about once a second.
ALTER TABLE metrics ADD COLUMN received_at INTEGER;
-- A lease's latest points and its recent rate, without scanning its stage's series.
CREATE INDEX metrics_by_lease ON metrics (lease_id, received_at, iteration);
