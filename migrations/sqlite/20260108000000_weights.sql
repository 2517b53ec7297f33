-- Weights uploaded to start a model from (issue 18: `models.X.init`), kept beside the
-- checkpoints the stages produce. The bytes are in the content-addressed blob store, like a
-- checkpoint's; a row is written only after its blob is published.
CREATE TABLE weights (
    id          TEXT PRIMARY KEY NOT NULL,
    name        TEXT NOT NULL,
    sha256      TEXT NOT NULL,
    size        INTEGER NOT NULL,
    created_at  INTEGER NOT NULL
);
