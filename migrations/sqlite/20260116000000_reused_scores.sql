-- Issue 19: a candidate whose blob was already scored on the same split, with the same data and
-- evaluation settings, takes those scores instead of being scored again (S2 and S4 score their
-- frozen teacher at iteration 0, which is the best an earlier stage already scored).
-- `score_key` says what the scores are a function of (`store::evaluations::score_key`); NULL
-- for a candidate whose scores are never reused (data without a fingerprint). `reused_from` is
-- the evaluation whose scores a reused one took.
ALTER TABLE evaluations ADD COLUMN score_key TEXT;
ALTER TABLE evaluations ADD COLUMN reused_from TEXT;
CREATE INDEX evaluations_by_score_key ON evaluations (score_key) WHERE status = 'done';
