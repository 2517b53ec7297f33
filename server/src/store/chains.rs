//! Chains and their stages: submission (one transaction), listing, detail, and the operator's
//! verbs (cancel, pause, resume, retry).
//!
//! A chain's status follows its stages ([`refresh_chain`]) except for the two an operator sets:
//! `paused` (no new leases; running stages go on) and `canceled` (terminal).

use std::collections::HashMap;

use icod_api::placement::{evaluation_waiting_reason, waiting_reason, WorkerFacts};
use icod_api::spec::ChainSpec;
use icod_api::stage::StageConfig;
use icod_api::status::{ChainStatus, EvaluationStatus, StageStatus};

use super::cache::{cache_key, settle, Scope};
use super::chain_state::{chain_event, chain_status, refresh_chain, Changed, CHANGED};
use super::{new_id, now_ms, Engine, Store, StoreError, StoreResult};
use crate::events::EventBody;

pub use icod_api::views::{Chain, ChainDetail, ChainPage, Stage};

/// The columns a [`Stage`] is read from (all but `depends_on`).
pub(crate) const STAGE_COLUMNS: &str = "id, chain_id, name, position, kind, teacher, student, \
     config, status, attempt, failures, max_attempts, not_before, current_lease, last_error, \
     started_at, finished_at, cache_key, cached_from, COALESCE(requires, '[]') AS requires";

/// Stages (or dependencies) a submission writes per INSERT: far more than any chain has, and
/// far below either engine's limit on parameters (13 a row).
const ROWS_PER_STATEMENT: usize = 500;

/// A stage of a submission, as its row is written.
struct NewStage<'a> {
    id: String,
    stage: &'a icod_api::spec::StagePlan,
    position: i64,
    config: String,
    requires: Option<String>,
    /// Known at submission for a stage without dependencies (it has no inputs), so that
    /// `settle` need not look up its inputs and store the key in statements of their own.
    cache_key: Option<String>,
}

/// SQL: the chain row's spec carries the tag bound as `$param` (`icod submit --tag`).
fn carries_tag(engine: Engine, param: u8) -> String {
    engine.json_array_has("spec", "tags", &format!("${param}"))
}

impl Store {
    /// Stores a validated spec as a chain and its stages, in one transaction.
    ///
    /// # Errors
    /// The spec must already have passed `ChainSpec::validate`; this does not validate again.
    /// `max_attempts` is the server's default, for a spec without `[retry] max_attempts`.
    pub async fn create_chain(&self, spec: &ChainSpec, max_attempts: u32) -> StoreResult<String> {
        let max_attempts = spec.retry.max_attempts.unwrap_or(max_attempts);
        let backoff_ms = spec
            .retry
            .backoff_seconds
            .map(|s| (s * 1000.0).round() as i64);
        let now = now_ms();
        let chain_id = new_id();
        let spec_json = serde_json::to_string(spec)
            .map_err(|e| StoreError::Corrupt(format!("spec does not serialize: {e}")))?;
        let mut tx = self.write().await?;
        let engine = Engine::of(&tx);
        sqlx::query(
            "INSERT INTO chains (id, name, spec, status, created_at, updated_at, cache)
             VALUES ($1, $2, $3, 'queued', $4, $4, $5)",
        )
        .bind(&chain_id)
        .bind(&spec.name)
        .bind(&spec_json)
        .bind(now)
        .bind(i64::from(spec.cache))
        .execute(&mut *tx)
        .await?;
        // N.B. all stages in one INSERT and all their dependencies in another: a statement a
        // row made a submit of the demo's seven stages 15 round trips on PostgreSQL, and each
        // dependency row there also pays two foreign-key checks (issue 19: submit latency).
        let plan = spec.stages();
        let mut ids = std::collections::HashMap::new();
        let mut rows = Vec::with_capacity(plan.len());
        let mut deps: Vec<(String, String)> = Vec::new();
        for (position, stage) in plan.iter().enumerate() {
            let id = new_id();
            // What a worker needs to run the stage, stored with it so that nothing edited
            // later can change a stage already submitted.
            let config = StageConfig::for_stage(spec, stage).map_err(StoreError::Corrupt)?;
            let config = serde_json::to_string(&config)
                .map_err(|e| StoreError::Corrupt(format!("stage config: {e}")))?;
            // What its worker must have: kept beside the config, never in it (nor in the cache
            // key), as placement changes nothing the stage computes.
            let models: Vec<&str> = std::iter::once(stage.teacher.as_str())
                .chain(stage.student.as_deref())
                .collect();
            let needs = spec
                .placement
                .for_stage(stage.kind, &models)
                .map_err(|e| StoreError::Corrupt(format!("placement of {}: {e}", stage.id)))?;
            let requires = (!needs.is_empty())
                .then(|| serde_json::to_string(&needs).expect("requirements serialize"));
            for dep in &stage.depends_on {
                let dep_id: &String = ids.get(dep).ok_or_else(|| {
                    StoreError::Corrupt(format!("plan: {} depends on unknown {dep}", stage.id))
                })?;
                deps.push((id.clone(), dep_id.clone()));
            }
            ids.insert(stage.id.clone(), id.clone());
            let cache_key = if stage.depends_on.is_empty() {
                let student = stage.student.as_deref();
                cache_key(stage.kind, &stage.teacher, student, &config, &[])?
            } else {
                None
            };
            rows.push(NewStage {
                id,
                stage,
                position: position as i64,
                config,
                requires,
                cache_key,
            });
        }
        let max_attempts = i64::from(max_attempts);
        // Whether a stage stored now has a succeeded twin: the only stage `settle` can
        // complete at a submission (the others wait for their dependencies, or have no
        // finished twin).
        let mut twins_finished = false;
        for chunk in rows.chunks(ROWS_PER_STATEMENT) {
            let sql = format!(
                "INSERT INTO stages (id, chain_id, name, position, kind, teacher, student, config,
                                     status, max_attempts, created_at, backoff_ms, requires,
                                     cache_key)
                 VALUES {}
                 RETURNING CASE WHEN EXISTS (
                     SELECT 1 FROM stages t
                     WHERE t.cache_key = stages.cache_key AND t.status = 'succeeded')
                 THEN 1 ELSE 0 END",
                engine.value_rows(1, chunk.len(), 14)
            );
            let mut q = sqlx::query_as::<_, (i64,)>(&sql);
            for row in chunk {
                q = q
                    .bind(&row.id)
                    .bind(&chain_id)
                    .bind(&row.stage.id)
                    .bind(row.position)
                    .bind(row.stage.kind.as_str())
                    .bind(&row.stage.teacher)
                    .bind(&row.stage.student)
                    .bind(&row.config)
                    .bind(StageStatus::Queued.as_str())
                    .bind(max_attempts)
                    .bind(now)
                    .bind(backoff_ms)
                    .bind(&row.requires)
                    .bind(&row.cache_key);
            }
            let twins: Vec<(i64,)> = q.fetch_all(&mut *tx).await?;
            twins_finished |= twins.iter().any(|&(finished,)| finished == 1);
        }
        for chunk in deps.chunks(ROWS_PER_STATEMENT) {
            let sql = format!(
                "INSERT INTO stage_deps (stage_id, depends_on) VALUES {}",
                engine.value_rows(1, chunk.len(), 2)
            );
            let mut q = sqlx::query(&sql);
            for (stage, dep) in chunk {
                q = q.bind(stage).bind(dep);
            }
            q.execute(&mut *tx).await?;
        }
        let mut events = vec![chain_event(&chain_id, ChainStatus::Queued)];
        // N.B. without a finished twin `settle` would find nothing to complete: its statement
        // is a round trip on PostgreSQL before the grant (issue 19: grant latency).
        if spec.cache && twins_finished {
            settle(&mut tx, &mut events, Scope::chain(&chain_id)).await?;
        }
        self.commit(tx, events).await?;
        Ok(chain_id)
    }

    /// Newest first. `cursor` is the last id of the previous page (ids are time-ordered).
    pub async fn list_chains(
        &self,
        status: Option<&str>,
        tag: Option<&str>,
        cursor: Option<&str>,
        limit: u32,
    ) -> StoreResult<ChainPage> {
        let mut chains = sqlx::query_as::<_, Chain>(&format!(
            "SELECT id, name, status, created_at, updated_at FROM chains
             WHERE ($1 IS NULL OR status = $1) AND ($2 IS NULL OR id < $2)
               AND ($4 IS NULL OR {})
             ORDER BY id DESC LIMIT $3",
            carries_tag(self.engine, 4)
        ))
        .bind(status)
        .bind(cursor)
        .bind(i64::from(limit) + 1)
        .bind(tag)
        .fetch_all(&self.pool)
        .await?;
        let next_cursor = if chains.len() > limit as usize {
            chains.truncate(limit as usize);
            chains.last().map(|c| c.id.clone())
        } else {
            None
        };
        Ok(ChainPage {
            chains,
            next_cursor,
        })
    }

    /// The ids of the chains whose spec carries `tag`, oldest first.
    pub async fn chains_tagged(&self, tag: &str) -> StoreResult<Vec<String>> {
        let mut conn = self.pool.acquire().await?;
        let ids: Vec<(String,)> = sqlx::query_as(&format!(
            "SELECT id FROM chains WHERE {} ORDER BY id",
            carries_tag(self.engine, 1)
        ))
        .bind(tag)
        .fetch_all(&mut *conn)
        .await?;
        Ok(ids.into_iter().map(|(id,)| id).collect())
    }

    pub async fn chain_detail(&self, id: &str) -> StoreResult<ChainDetail> {
        let mut conn = self.pool.acquire().await?;
        let row: Option<(String, String, ChainStatus, String, i64, i64)> = sqlx::query_as(
            "SELECT id, name, status, spec, created_at, updated_at FROM chains WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
        let (id, name, status, spec, created_at, updated_at) =
            row.ok_or_else(|| StoreError::not_found("chain", id))?;
        let spec = serde_json::from_str(&spec)
            .map_err(|e| StoreError::Corrupt(format!("chain {id} spec: {e}")))?;
        let mut stages = sqlx::query_as::<_, Stage>(&format!(
            "SELECT {STAGE_COLUMNS} FROM stages WHERE chain_id = $1 ORDER BY position"
        ))
        .bind(&id)
        .fetch_all(&mut *conn)
        .await?;
        let deps: Vec<(String, String)> = sqlx::query_as(
            // N.B. from the chain's own stages (`stages_by_chain`) to their dependencies (the
            // primary key of stage_deps): filtering on the dependency's chain scanned every
            // row of stage_deps, which made each submission cost more than the one before.
            "SELECT d.stage_id, p.name FROM stages s
             JOIN stage_deps d ON d.stage_id = s.id
             JOIN stages p ON p.id = d.depends_on
             WHERE s.chain_id = $1 ORDER BY p.position",
        )
        .bind(&id)
        .fetch_all(&mut *conn)
        .await?;
        for stage in &mut stages {
            stage.depends_on = deps
                .iter()
                .filter(|(s, _)| *s == stage.id)
                .map(|(_, n)| n.clone())
                .collect();
        }
        drop(conn);
        for (stage_id, evaluation) in self.chain_evaluations(&id).await? {
            if let Some(stage) = stages.iter_mut().find(|s| s.id == stage_id) {
                stage.evaluations.push(evaluation);
            }
        }
        self.explain_waiting(status, &mut stages).await?;
        Ok(ChainDetail {
            chain: Chain {
                id,
                name,
                status,
                created_at,
                updated_at,
            },
            spec,
            stages,
        })
    }

    /// Sets [`Stage::waiting`] on the stages of a chain in `status` that could run now but
    /// need what no registered worker has, and `waiting` on the queued evaluations of placed
    /// stages that no worker able to take them is free for.
    async fn explain_waiting(&self, status: ChainStatus, stages: &mut [Stage]) -> StoreResult<()> {
        if !matches!(status, ChainStatus::Queued | ChainStatus::Running) {
            return Ok(());
        }
        let succeeded = |name: &String| {
            stages
                .iter()
                .any(|s| s.name == *name && s.status == StageStatus::Succeeded)
        };
        let blocked: Vec<usize> = (0..stages.len())
            .filter(|&i| {
                let s = &stages[i];
                s.status == StageStatus::Queued
                    && !s.requires.is_empty()
                    && s.depends_on.iter().all(succeeded)
            })
            .collect();
        // Evaluations of a placed stage go only to workers that meet its requirements too.
        let placed_evaluations = |s: &Stage| {
            !s.requires.is_empty()
                && s.evaluations
                    .iter()
                    .any(|e| e.status == EvaluationStatus::Queued)
        };
        let evaluating = stages.iter().any(placed_evaluations);
        if blocked.is_empty() && !evaluating {
            return Ok(());
        }
        let registered = self.workers().await?;
        let workers: Vec<(String, WorkerFacts)> = registered
            .iter()
            .map(|w| (w.name.clone(), w.facts()))
            .collect();
        for i in blocked {
            stages[i].waiting = waiting_reason(&stages[i].requires, &workers);
        }
        if evaluating {
            let running = self.what_workers_run().await?;
            let workers: Vec<(String, WorkerFacts, Option<String>)> = registered
                .iter()
                .map(|w| (w.name.clone(), w.facts(), running.get(&w.id).cloned()))
                .collect();
            for stage in stages.iter_mut().filter(|s| placed_evaluations(s)) {
                let why = evaluation_waiting_reason(&stage.requires, &workers);
                for e in &mut stage.evaluations {
                    if e.status == EvaluationStatus::Queued {
                        e.waiting = why.clone();
                    }
                }
            }
        }
        Ok(())
    }

    /// What each busy worker runs, by worker id: the stage of its active lease, or the stage
    /// whose evaluation it is scoring.
    async fn what_workers_run(&self) -> StoreResult<HashMap<String, String>> {
        let rows: Vec<(String, String)> = sqlx::query_as(
            "SELECT l.worker_id, s.name FROM leases l JOIN stages s ON s.id = l.stage_id
             WHERE l.status = 'active'
             UNION ALL
             SELECT e.worker_id, 'an evaluation of ' || s.name
             FROM evaluations e JOIN stages s ON s.id = e.stage_id
             WHERE e.status = 'running' AND e.worker_id IS NOT NULL",
        )
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.into_iter().collect())
    }

    /// Cancels a chain: stages not yet finished become `canceled`. A worker running one is
    /// told to stop at its next heartbeat. Cancelling twice is not an error.
    pub async fn cancel_chain(&self, id: &str) -> StoreResult<()> {
        let mut tx = self.write().await?;
        match chain_status(&mut tx, id).await? {
            ChainStatus::Canceled => return Ok(()),
            ChainStatus::Succeeded => {
                return Err(StoreError::Conflict(format!(
                    "chain {id} has succeeded; there is nothing to cancel"
                )))
            }
            _ => {}
        }
        let now = now_ms();
        let stages = sqlx::query_as::<_, Changed>(&format!(
            "UPDATE stages SET status = 'canceled', finished_at = $2
             WHERE chain_id = $1 AND status IN ('queued', 'running') {CHANGED}"
        ))
        .bind(id)
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        sqlx::query("UPDATE chains SET status = 'canceled', updated_at = $2 WHERE id = $1")
            .bind(id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        let mut events: Vec<EventBody> = stages.into_iter().map(EventBody::from).collect();
        events.push(chain_event(id, ChainStatus::Canceled));
        self.commit(tx, events).await?;
        Ok(())
    }

    /// Stops granting the chain's stages; running ones go on. Idempotent.
    pub async fn pause_chain(&self, id: &str) -> StoreResult<()> {
        let mut tx = self.write().await?;
        match chain_status(&mut tx, id).await? {
            ChainStatus::Paused => return Ok(()),
            ChainStatus::Queued | ChainStatus::Running => {}
            other => {
                return Err(StoreError::Conflict(format!(
                    "chain {id} is {other}; only a queued or running chain can be paused"
                )))
            }
        }
        let now = now_ms();
        sqlx::query("UPDATE chains SET status = 'paused', updated_at = $2 WHERE id = $1")
            .bind(id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        self.commit(tx, vec![chain_event(id, ChainStatus::Paused)])
            .await?;
        Ok(())
    }

    /// Lifts a pause. Resuming a chain that is not paused but still live is not an error.
    pub async fn resume_chain(&self, id: &str) -> StoreResult<()> {
        let mut tx = self.write().await?;
        match chain_status(&mut tx, id).await? {
            ChainStatus::Paused => {}
            ChainStatus::Queued | ChainStatus::Running => return Ok(()),
            other => {
                return Err(StoreError::Conflict(format!(
                    "chain {id} is {other}; only a paused chain can be resumed"
                )))
            }
        }
        // Leave `paused` first, or refresh_chain keeps it.
        sqlx::query("UPDATE chains SET status = 'queued' WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        // N.B. announced as it ends up, not as the intermediate `queued`.
        let mut events: Vec<EventBody> = refresh_chain(&mut tx, id).await?.into_iter().collect();
        if events.is_empty() {
            events.push(chain_event(id, ChainStatus::Queued));
        }
        settle(&mut tx, &mut events, Scope::chain(id)).await?;
        self.commit(tx, events).await?;
        Ok(())
    }

    /// Puts the chain's failed stages back in the queue with a fresh set of attempts.
    pub async fn retry_chain(&self, id: &str) -> StoreResult<u64> {
        let mut tx = self.write().await?;
        let status = chain_status(&mut tx, id).await?;
        if status == ChainStatus::Canceled {
            return Err(StoreError::Conflict(format!(
                "chain {id} is canceled; submit it again instead"
            )));
        }
        let stages = sqlx::query_as::<_, Changed>(&format!(
            "UPDATE stages SET status = 'queued', failures = 0, not_before = 0,
                               finished_at = NULL
             WHERE chain_id = $1 AND status = 'failed' {CHANGED}"
        ))
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        let done = stages.len() as u64;
        if done == 0 {
            return Err(StoreError::Conflict(format!(
                "chain {id} has no failed stage to retry"
            )));
        }
        let mut events: Vec<EventBody> = stages.into_iter().map(EventBody::from).collect();
        events.extend(refresh_chain(&mut tx, id).await?);
        settle(&mut tx, &mut events, Scope::chain(id)).await?;
        self.commit(tx, events).await?;
        Ok(done)
    }
}
