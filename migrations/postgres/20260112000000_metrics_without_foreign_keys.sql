-- A stored metric point no longer pays for two foreign-key checks that cannot fail: the lease
-- fence writes every batch (see ../sqlite's migration of the same name).
ALTER TABLE metrics DROP CONSTRAINT metrics_stage_id_fkey;
ALTER TABLE metrics DROP CONSTRAINT metrics_lease_id_fkey;
