-- Validation as its own jobs (issue 19); the columns are explained in the SQLite migration of
-- the same name.
CREATE TABLE evaluations (
    id           TEXT COLLATE "C" PRIMARY KEY,
    stage_id     TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    lease_id     TEXT COLLATE "C" NOT NULL REFERENCES leases (id),
    attempt      BIGINT NOT NULL,
    model        TEXT NOT NULL,
    iteration    BIGINT NOT NULL,
    split        TEXT NOT NULL,
    sha256       TEXT NOT NULL,
    size         BIGINT NOT NULL,
    status       TEXT NOT NULL DEFAULT 'queued'
                 CHECK (status IN ('queued', 'running', 'done', 'failed', 'discarded')),
    worker_id    TEXT COLLATE "C" REFERENCES workers (id),
    expires_at   BIGINT,
    failures     BIGINT NOT NULL DEFAULT 0,
    created_at   BIGINT NOT NULL,
    started_at   BIGINT,
    finished_at  BIGINT,
    scores       TEXT,
    last_error   TEXT
);
CREATE UNIQUE INDEX evaluations_once ON evaluations (lease_id, model, iteration, split);
CREATE INDEX evaluations_by_stage ON evaluations (stage_id, status);
CREATE INDEX evaluations_open ON evaluations (status, created_at) WHERE status IN ('queued', 'running');
