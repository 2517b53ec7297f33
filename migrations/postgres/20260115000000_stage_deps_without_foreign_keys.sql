-- Issue 19: submission cost (see ../sqlite's migration of the same name). Each dependency row
-- paid for two foreign-key checks that cannot fail, and on PostgreSQL each check locks the
-- stage row it finds: the six dependencies of the demo's chain were the submit's dearest
-- statement (0.9 ms of 4).
ALTER TABLE stage_deps DROP CONSTRAINT stage_deps_stage_id_fkey;
ALTER TABLE stage_deps DROP CONSTRAINT stage_deps_depends_on_fkey;
