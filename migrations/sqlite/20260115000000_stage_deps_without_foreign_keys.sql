-- Issue 19: submission cost. A dependency row paid for two foreign-key lookups that can never
-- fail: `Store::create_chain` writes it in the transaction that writes both its stages, with
-- ids it has just made, and stages are never deleted. On PostgreSQL each check also locks the
-- stage row it finds. SQLite cannot drop a constraint: the table is built again.
CREATE TABLE stage_deps_new (
    stage_id    TEXT NOT NULL,
    depends_on  TEXT NOT NULL,
    PRIMARY KEY (stage_id, depends_on)
);
INSERT INTO stage_deps_new (stage_id, depends_on) SELECT stage_id, depends_on FROM stage_deps;
DROP TABLE stage_deps;
ALTER TABLE stage_deps_new RENAME TO stage_deps;
