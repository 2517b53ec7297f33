-- The stage cache (issue 5, item 3). A stage's cache key is a sha256 over its kind, model names,
-- resolved config, its inputs' sha256, the dataset fingerprint and the server's code version
-- (see server/src/store/cache.rs); NULL when the stage is not ready yet or is not cacheable.

-- The spec's `cache` flag: 0 = always run this chain's stages, never reuse.
ALTER TABLE chains ADD COLUMN cache INTEGER NOT NULL DEFAULT 1;
ALTER TABLE stages ADD COLUMN cache_key TEXT;
-- Lineage of a stage completed from the cache: the stage that produced the outputs it reuses
-- (always the original producer, never another cached stage).
ALTER TABLE stages ADD COLUMN cached_from TEXT REFERENCES stages (id);
CREATE INDEX stages_by_cache_key ON stages (cache_key, status) WHERE cache_key IS NOT NULL;
