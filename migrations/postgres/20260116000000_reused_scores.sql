-- Issue 19: scores reused for a blob already scored (see ../sqlite's migration of the same
-- name).
ALTER TABLE evaluations ADD COLUMN score_key TEXT COLLATE "C";
ALTER TABLE evaluations ADD COLUMN reused_from TEXT COLLATE "C";
CREATE INDEX evaluations_by_score_key ON evaluations (score_key) WHERE status = 'done';
