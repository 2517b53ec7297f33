-- icod's schema on PostgreSQL: the tables SQLite's migrations (../sqlite) build, as they stand
-- after all of them, in one step (a PostgreSQL database has no older schema to carry forward).
-- Later changes come as new migrations in both folders.
--
-- Kept to the types sqlx's Any driver reads on both engines: BIGINT for every integer (times
-- are Unix milliseconds), DOUBLE PRECISION, TEXT. Flags are 0/1 integers and JSON is text, as
-- on SQLite, so one set of statements serves both. Ids and names sort bytewise (COLLATE "C"),
-- as SQLite compares text: the chain list pages by `id <` a cursor.

CREATE TABLE tokens (
    id          TEXT COLLATE "C" PRIMARY KEY,
    name        TEXT NOT NULL,
    role        TEXT NOT NULL CHECK (role IN ('admin', 'worker', 'reader')),
    hash        TEXT NOT NULL UNIQUE,
    created_at  BIGINT NOT NULL,
    revoked_at  BIGINT
);

CREATE TABLE chains (
    id          TEXT COLLATE "C" PRIMARY KEY,
    name        TEXT NOT NULL,
    spec        TEXT NOT NULL,
    status      TEXT NOT NULL
                CHECK (status IN ('queued', 'running', 'paused', 'succeeded', 'failed', 'canceled')),
    created_at  BIGINT NOT NULL,
    updated_at  BIGINT NOT NULL,
    cache       BIGINT NOT NULL DEFAULT 1 CHECK (cache IN (0, 1))
);
CREATE INDEX chains_by_status ON chains (status, id);

CREATE TABLE stages (
    id              TEXT COLLATE "C" PRIMARY KEY,
    chain_id        TEXT COLLATE "C" NOT NULL REFERENCES chains (id),
    name            TEXT COLLATE "C" NOT NULL,
    position        BIGINT NOT NULL,
    kind            TEXT NOT NULL CHECK (kind IN ('s1', 's2', 's3', 's4')),
    teacher         TEXT COLLATE "C" NOT NULL,
    student         TEXT COLLATE "C",
    config          TEXT NOT NULL,
    status          TEXT NOT NULL
                    CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
    attempt         BIGINT NOT NULL DEFAULT 0,
    failures        BIGINT NOT NULL DEFAULT 0,
    max_attempts    BIGINT NOT NULL,
    not_before      BIGINT NOT NULL DEFAULT 0,
    current_lease   TEXT COLLATE "C",
    last_error      TEXT,
    started_at      BIGINT,
    finished_at     BIGINT,
    created_at      BIGINT NOT NULL,
    cache_key       TEXT COLLATE "C",
    cached_from     TEXT COLLATE "C" REFERENCES stages (id),
    backoff_ms      BIGINT,
    requires        TEXT,
    UNIQUE (chain_id, name)
);
CREATE INDEX stages_queued ON stages (not_before) WHERE status = 'queued';
CREATE INDEX stages_by_chain ON stages (chain_id, position);
CREATE INDEX stages_by_cache_key ON stages (cache_key, status) WHERE cache_key IS NOT NULL;
CREATE INDEX stages_placed ON stages (chain_id, position)
    WHERE status = 'queued' AND requires IS NOT NULL;

CREATE TABLE stage_deps (
    stage_id    TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    depends_on  TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    PRIMARY KEY (stage_id, depends_on)
);

CREATE TABLE workers (
    id              TEXT COLLATE "C" PRIMARY KEY,
    name            TEXT NOT NULL,
    token_id        TEXT COLLATE "C" NOT NULL REFERENCES tokens (id),
    registered_at   BIGINT NOT NULL,
    last_seen_at    BIGINT NOT NULL,
    host            TEXT,
    cores           BIGINT,
    memory_mib      BIGINT,
    version         TEXT,
    key_hash        TEXT,
    labels          TEXT NOT NULL DEFAULT '{}'
);
CREATE UNIQUE INDEX workers_by_key ON workers (key_hash) WHERE key_hash IS NOT NULL;

CREATE TABLE leases (
    id            TEXT COLLATE "C" PRIMARY KEY,
    stage_id      TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    worker_id     TEXT COLLATE "C" NOT NULL REFERENCES workers (id),
    attempt       BIGINT NOT NULL,
    status        TEXT NOT NULL
                  CHECK (status IN ('active', 'completed', 'failed', 'expired', 'canceled')),
    granted_at    BIGINT NOT NULL,
    expires_at    BIGINT NOT NULL,
    ended_at      BIGINT,
    reason        TEXT,
    resumed_from  BIGINT,
    UNIQUE (stage_id, attempt)
);
CREATE UNIQUE INDEX one_active_lease_per_stage ON leases (stage_id) WHERE status = 'active';
CREATE INDEX leases_active ON leases (expires_at) WHERE status = 'active';

CREATE TABLE checkpoints (
    id          TEXT COLLATE "C" PRIMARY KEY,
    stage_id    TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    lease_id    TEXT COLLATE "C" NOT NULL REFERENCES leases (id),
    attempt     BIGINT NOT NULL,
    kind        TEXT NOT NULL CHECK (kind IN ('resume', 'best', 'last')),
    model       TEXT COLLATE "C" NOT NULL,
    sha256      TEXT NOT NULL,
    size        BIGINT NOT NULL,
    created_at  BIGINT NOT NULL,
    iteration   BIGINT
);
CREATE INDEX checkpoints_by_stage ON checkpoints (stage_id, kind, created_at);

CREATE TABLE checkpoint_consumers (
    checkpoint_id   TEXT COLLATE "C" NOT NULL REFERENCES checkpoints (id),
    stage_id        TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    lease_id        TEXT COLLATE "C" NOT NULL REFERENCES leases (id),
    PRIMARY KEY (checkpoint_id, lease_id)
);

-- `id` orders the points as they arrived (the count of points stored is in `counters`).
CREATE TABLE metrics (
    id           BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY,
    stage_id     TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    lease_id     TEXT COLLATE "C" NOT NULL REFERENCES leases (id),
    attempt      BIGINT NOT NULL,
    iteration    BIGINT NOT NULL,
    key          TEXT COLLATE "C" NOT NULL,
    value        DOUBLE PRECISION NOT NULL,
    received_at  BIGINT
);
CREATE INDEX metrics_series ON metrics (stage_id, key, iteration);
CREATE INDEX metrics_by_lease ON metrics (lease_id, received_at, iteration);
CREATE UNIQUE INDEX metrics_once_per_lease ON metrics (lease_id, key, iteration);

CREATE TABLE discarded_metrics (
    id            BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY,
    stage_id      TEXT COLLATE "C" NOT NULL REFERENCES stages (id),
    lease_id      TEXT COLLATE "C" NOT NULL REFERENCES leases (id),
    attempt       BIGINT NOT NULL,
    iteration     BIGINT NOT NULL,
    key           TEXT COLLATE "C" NOT NULL,
    value         DOUBLE PRECISION NOT NULL,
    received_at   BIGINT,
    discarded_by  TEXT COLLATE "C" NOT NULL REFERENCES leases (id)
);
CREATE INDEX discarded_metrics_by_lease ON discarded_metrics (lease_id, key, iteration);

CREATE TABLE weights (
    id          TEXT COLLATE "C" PRIMARY KEY,
    name        TEXT NOT NULL,
    sha256      TEXT NOT NULL,
    size        BIGINT NOT NULL,
    created_at  BIGINT NOT NULL
);
