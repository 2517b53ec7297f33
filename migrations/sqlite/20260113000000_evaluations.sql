-- Validation as its own jobs (issue 19): each candidate checkpoint a trainer uploads at a
-- validation point is scored on each validation split by whichever worker leases the job.
-- The row keeps the candidate's blob (sha256, size) until the stage picks its best, the job's
-- lease (worker, expiry), and the scores (`scores`, JSON of icod_api::evaluation::Scores).
CREATE TABLE evaluations (
    id           TEXT PRIMARY KEY NOT NULL,
    stage_id     TEXT NOT NULL REFERENCES stages (id),
    -- The training lease (and attempt) that wrote the candidate: its points are stored under it.
    lease_id     TEXT NOT NULL REFERENCES leases (id),
    attempt      INTEGER NOT NULL,
    model        TEXT NOT NULL,
    iteration    INTEGER NOT NULL,
    split        TEXT NOT NULL,
    sha256       TEXT NOT NULL,
    size         INTEGER NOT NULL,
    status       TEXT NOT NULL DEFAULT 'queued'
                 CHECK (status IN ('queued', 'running', 'done', 'failed', 'discarded')),
    worker_id    TEXT REFERENCES workers (id),
    expires_at   INTEGER,
    failures     INTEGER NOT NULL DEFAULT 0,
    created_at   INTEGER NOT NULL,
    started_at   INTEGER,
    finished_at  INTEGER,
    scores       TEXT,
    last_error   TEXT
);
CREATE UNIQUE INDEX evaluations_once ON evaluations (lease_id, model, iteration, split);
CREATE INDEX evaluations_by_stage ON evaluations (stage_id, status);
-- The grant reads the oldest queued job; the sweeper the running ones.
CREATE INDEX evaluations_open ON evaluations (status, created_at) WHERE status IN ('queued', 'running');
