-- icod's orchestrator schema. Times are milliseconds since the Unix epoch (INTEGER); ids are
-- UUID v7 strings (time-ordered, so `ORDER BY id` is creation order).

CREATE TABLE tokens (
    id          TEXT PRIMARY KEY NOT NULL,
    name        TEXT NOT NULL,
    role        TEXT NOT NULL CHECK (role IN ('admin', 'worker', 'reader')),
    -- sha256 of the secret, hex; the secret itself is never stored.
    hash        TEXT NOT NULL UNIQUE,
    created_at  INTEGER NOT NULL,
    revoked_at  INTEGER
);

CREATE TABLE chains (
    id          TEXT PRIMARY KEY NOT NULL,
    name        TEXT NOT NULL,
    -- The submitted ChainSpec as JSON, after validation.
    spec        TEXT NOT NULL,
    status      TEXT NOT NULL
                CHECK (status IN ('queued', 'running', 'paused', 'succeeded', 'failed', 'canceled')),
    created_at  INTEGER NOT NULL,
    updated_at  INTEGER NOT NULL
);
CREATE INDEX chains_by_status ON chains (status, id);

CREATE TABLE stages (
    id              TEXT PRIMARY KEY NOT NULL,
    chain_id        TEXT NOT NULL REFERENCES chains (id),
    -- The plan's id, e.g. `s2:L>B`; unique within a chain.
    name            TEXT NOT NULL,
    position        INTEGER NOT NULL,
    kind            TEXT NOT NULL CHECK (kind IN ('s1', 's2', 's3', 's4')),
    teacher         TEXT NOT NULL,
    student         TEXT,
    -- Everything a worker needs to run the stage (settings, kd, model specs, dataset), JSON.
    config          TEXT NOT NULL,
    -- `queued` covers stages still waiting on dependencies: readiness is checked at grant time.
    status          TEXT NOT NULL
                    CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
    -- Leases granted so far; the current lease runs attempt number `attempt`.
    attempt         INTEGER NOT NULL DEFAULT 0,
    -- Attempts used up by failures (lost workers do not count).
    failures        INTEGER NOT NULL DEFAULT 0,
    max_attempts    INTEGER NOT NULL,
    -- Backoff: not granted before this time.
    not_before      INTEGER NOT NULL DEFAULT 0,
    current_lease   TEXT,
    last_error      TEXT,
    started_at      INTEGER,
    finished_at     INTEGER,
    created_at      INTEGER NOT NULL,
    UNIQUE (chain_id, name)
);
CREATE INDEX stages_queued ON stages (not_before) WHERE status = 'queued';
CREATE INDEX stages_by_chain ON stages (chain_id, position);

CREATE TABLE stage_deps (
    stage_id    TEXT NOT NULL REFERENCES stages (id),
    depends_on  TEXT NOT NULL REFERENCES stages (id),
    PRIMARY KEY (stage_id, depends_on)
);

CREATE TABLE workers (
    id              TEXT PRIMARY KEY NOT NULL,
    name            TEXT NOT NULL,
    token_id        TEXT NOT NULL REFERENCES tokens (id),
    registered_at   INTEGER NOT NULL,
    last_seen_at    INTEGER NOT NULL
);

CREATE TABLE leases (
    id          TEXT PRIMARY KEY NOT NULL,
    stage_id    TEXT NOT NULL REFERENCES stages (id),
    worker_id   TEXT NOT NULL REFERENCES workers (id),
    attempt     INTEGER NOT NULL,
    status      TEXT NOT NULL
                CHECK (status IN ('active', 'completed', 'failed', 'expired', 'canceled')),
    granted_at  INTEGER NOT NULL,
    expires_at  INTEGER NOT NULL,
    ended_at    INTEGER,
    -- Why the lease ended (expiry, failure message), for people reading the history.
    reason      TEXT,
    UNIQUE (stage_id, attempt)
);
-- N.B. the database itself refuses a second live lease on one stage, whatever the code does.
CREATE UNIQUE INDEX one_active_lease_per_stage ON leases (stage_id) WHERE status = 'active';
CREATE INDEX leases_active ON leases (expires_at) WHERE status = 'active';

CREATE TABLE checkpoints (
    id          TEXT PRIMARY KEY NOT NULL,
    stage_id    TEXT NOT NULL REFERENCES stages (id),
    lease_id    TEXT NOT NULL REFERENCES leases (id),
    attempt     INTEGER NOT NULL,
    kind        TEXT NOT NULL CHECK (kind IN ('resume', 'best', 'last')),
    model       TEXT NOT NULL,
    sha256      TEXT NOT NULL,
    size        INTEGER NOT NULL,
    created_at  INTEGER NOT NULL
);
CREATE INDEX checkpoints_by_stage ON checkpoints (stage_id, kind, created_at);

-- Lineage: which stage (and which of its leases) consumed a checkpoint as an input.
CREATE TABLE checkpoint_consumers (
    checkpoint_id   TEXT NOT NULL REFERENCES checkpoints (id),
    stage_id        TEXT NOT NULL REFERENCES stages (id),
    lease_id        TEXT NOT NULL REFERENCES leases (id),
    PRIMARY KEY (checkpoint_id, lease_id)
);

CREATE TABLE metrics (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    stage_id    TEXT NOT NULL REFERENCES stages (id),
    lease_id    TEXT NOT NULL REFERENCES leases (id),
    attempt     INTEGER NOT NULL,
    iteration   INTEGER NOT NULL,
    key         TEXT NOT NULL,
    value       REAL NOT NULL
);
CREATE INDEX metrics_series ON metrics (stage_id, key, iteration);
