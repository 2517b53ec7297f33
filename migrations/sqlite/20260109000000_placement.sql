-- Placement by capability (issue 19): the labels a worker registered with, and what a stage
-- needs of the worker that runs it.
-- A JSON object of `key` → `value` (`""` for a bare label); `{}` for workers older than labels.
ALTER TABLE workers ADD COLUMN labels TEXT NOT NULL DEFAULT '{}';
-- A JSON array of requirements (`icod_api::placement::Need`); NULL: any worker may run it.
ALTER TABLE stages ADD COLUMN requires TEXT;
-- The grant looks for ready stages with requirements apart from the rest.
CREATE INDEX stages_placed ON stages (chain_id, position)
    WHERE status = 'queued' AND requires IS NOT NULL;
