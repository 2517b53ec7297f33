//! Leases: the grant, heartbeats, completion, failure, and expiry (workers themselves are
//! `store::workers`).
//!
//! Attempt accounting: `stages.attempt` counts leases granted (the n-th lease runs attempt n);
//! `stages.failures` counts attempts used up. An expired lease (a lost worker) requeues the stage
//! without touching `failures`; a failure reported by the worker increments it, and the stage is
//! retried after a backoff only while `failures < max_attempts` and the failure is retryable.

use std::time::{Duration, Instant};

pub use icod_api::lease::{Grant, HeartbeatReply, StageOutcome};
use icod_api::placement::{unmet, Need, WorkerFacts};
use icod_api::spec::StageKind;
use icod_api::status::{ChainStatus, LeaseStatus, StageStatus};
use serde::{Deserialize, Serialize};
use sqlx::AnyConnection;

use super::cache::cache_key;
use super::chain_state::{refresh_chain, refresh_chain_from, Changed, CHANGED};
use super::checkpoints::{stage_inputs, Checkpoint, CHECKPOINT_COLUMNS};
use super::evaluations::{discard_redone_evaluations, finish_if_evaluated};
use super::fence::{fence, standing, Failure, Standing};
use super::packs::discard_redone;
use super::weights::stage_init;
use super::workers::{mark_seen, seen_facts};
use super::{ms, new_id, now_ms, Engine, Store, StoreError, StoreResult};
use crate::events::EventBody;

/// One attempt at a stage, for people and tests following a stage's history.
#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct LeaseRecord {
    pub id: String,
    pub attempt: i64,
    pub worker_id: String,
    pub status: LeaseStatus,
    pub granted_at: i64,
    pub expires_at: i64,
    pub ended_at: Option<i64>,
    /// Why it ended (expiry, the failure message).
    pub reason: Option<String>,
    /// The iteration it continued from; `None` when it started afresh.
    pub resumed_from: Option<i64>,
}

#[derive(sqlx::FromRow)]
struct Claimed {
    id: String,
    chain_id: String,
    attempt: i64,
    name: String,
    kind: StageKind,
    teacher: String,
    student: Option<String>,
    config: String,
    cache_key: Option<String>,
    /// How many stages it depends on: with none, it has no inputs to look up.
    dependencies: i64,
    /// Its chain's status before the grant, for [`refresh_chain_from`].
    chain_status: ChainStatus,
}

/// The checkpoints a new attempt of `stage_id` continues from, and their iteration: for every
/// model in `learners`, its newest resume checkpoint of the newest iteration that all of them
/// reached (two-model stages upload one per model, so a kill between the uploads leaves that
/// iteration unpaired and the one before is used), and the newest best checkpoint written up
/// to that iteration, which is the best the resume checkpoint's own record names. `None` when
/// no iteration has a resume checkpoint of every learner: the attempt starts afresh.
pub(crate) async fn resume_set(
    conn: &mut AnyConnection,
    stage_id: &str,
    learners: &[String],
) -> StoreResult<Option<(i64, Vec<Checkpoint>)>> {
    let models = serde_json::to_string(learners).expect("strings serialize");
    let iteration: Option<(i64,)> = sqlx::query_as(&format!(
        "SELECT iteration FROM checkpoints
         WHERE stage_id = $1 AND kind = 'resume' AND iteration IS NOT NULL
           AND model IN ({})
         GROUP BY iteration HAVING COUNT(DISTINCT model) = $3
         ORDER BY iteration DESC LIMIT 1",
        Engine::of(conn).json_strings("$2")
    ))
    .bind(stage_id)
    .bind(&models)
    .bind(learners.len() as i64)
    .fetch_optional(&mut *conn)
    .await?;
    let Some((iteration,)) = iteration else {
        return Ok(None);
    };
    let mut set = Vec::with_capacity(2 * learners.len());
    for model in learners {
        let picks = [
            "kind = 'resume' AND iteration = $3 ORDER BY created_at DESC, id DESC",
            "kind = 'best' AND iteration <= $3 ORDER BY iteration DESC, created_at DESC, id DESC",
        ];
        for pick in picks {
            let found = sqlx::query_as::<_, Checkpoint>(&format!(
                "SELECT {CHECKPOINT_COLUMNS} FROM checkpoints
                 WHERE stage_id = $1 AND model = $2 AND {pick} LIMIT 1"
            ))
            .bind(stage_id)
            .bind(model)
            .bind(iteration)
            .fetch_optional(&mut *conn)
            .await?;
            set.extend(found);
        }
    }
    Ok(Some((iteration, set)))
}

/// SQL: stage `s` of chain `c` may be granted at the time bound as `now`: queued, past its
/// backoff, in a chain neither paused nor canceled, every stage it depends on succeeded, and no
/// twin with its cache key running (see [`Store::grant`]).
fn ready(now: &str) -> String {
    format!(
        "s.status = 'queued' AND s.not_before <= {now}
         AND c.status IN ('queued', 'running')
         AND NOT EXISTS (
             SELECT 1 FROM stage_deps d JOIN stages p ON p.id = d.depends_on
             WHERE d.stage_id = s.id AND p.status != 'succeeded')
         AND NOT (c.cache = 1 AND s.cache_key IS NOT NULL AND EXISTS (
             SELECT 1 FROM stages t
             WHERE t.cache_key = s.cache_key AND t.status = 'running'))"
    )
}

/// What [`ready_now`] found: some stage is ready, and whether one with placement
/// requirements is.
struct Ready {
    placed: bool,
}

/// Whether some stage may be granted now (to some worker), and whether one with placement
/// requirements is among them; read by `executor`: the pool, or a write transaction that
/// asks what its own changes made ready.
async fn ready_now<'e>(
    executor: impl sqlx::Executor<'e, Database = sqlx::Any>,
) -> StoreResult<Option<Ready>> {
    let (any, placed): (i64, i64) = sqlx::query_as(&format!(
        "SELECT
             CASE WHEN EXISTS (SELECT 1 FROM stages s JOIN chains c ON c.id = s.chain_id
                               WHERE {ready}) THEN 1 ELSE 0 END,
             CASE WHEN EXISTS (SELECT 1 FROM stages s JOIN chains c ON c.id = s.chain_id
                               WHERE s.requires IS NOT NULL AND {ready}) THEN 1 ELSE 0 END",
        ready = ready("$1")
    ))
    .bind(now_ms())
    .fetch_one(executor)
    .await?;
    Ok((any == 1).then_some(Ready {
        placed: placed == 1,
    }))
}

/// The first ready stage, in grant order, whose placement requirements `worker` meets; `None`
/// when no ready stage with requirements is one it may run. Stages with requirements are few
/// and kept in their own index (`stages_placed`), so this reads only them.
async fn first_placed_stage(
    conn: &mut AnyConnection,
    now: i64,
    worker: &WorkerFacts,
) -> StoreResult<Option<String>> {
    let rows: Vec<(String, String)> = sqlx::query_as(&format!(
        "SELECT s.id, s.requires FROM stages s JOIN chains c ON c.id = s.chain_id
         WHERE s.requires IS NOT NULL AND {}
         ORDER BY c.id, s.position",
        ready("$1")
    ))
    .bind(now)
    .fetch_all(conn)
    .await?;
    for (id, requires) in rows {
        if fits(&id, &requires, worker)? {
            return Ok(Some(id));
        }
    }
    Ok(None)
}

/// Whether `worker` meets stage `stage_id`'s `requires` (its stored JSON list of needs).
pub(crate) fn fits(stage_id: &str, requires: &str, worker: &WorkerFacts) -> StoreResult<bool> {
    let needs: Vec<Need> = serde_json::from_str(requires)
        .map_err(|e| StoreError::Corrupt(format!("stage {stage_id} requires: {e}")))?;
    Ok(unmet(&needs, worker).is_empty())
}

impl Store {
    /// Grants the oldest ready stage to `worker_id`, or `None` when no stage is ready.
    ///
    /// A stage is ready when it is queued, past its backoff, in a chain neither paused nor
    /// canceled, and every stage it depends on has succeeded. The claim is one
    /// `UPDATE … WHERE id = (SELECT …) AND status = 'queued' RETURNING` under the write lock,
    /// so two workers can never be granted the same stage; on PostgreSQL its `SELECT` also
    /// locks the row it picks (`FOR UPDATE … SKIP LOCKED`), so the claim stays single even
    /// for a writer outside the lock, and the `status = 'queued'` of the `UPDATE` is checked
    /// again on the row as it is after any concurrent change. The partial unique index
    /// `one_active_lease_per_stage` backs that up in the schema.
    ///
    /// A stage with placement requirements (`[placement]`) goes only to a worker that meets
    /// them: the one such stage this worker may run, if any, competes in the same order.
    ///
    /// A stage of a caching chain whose cache key equals that of a stage running now waits:
    /// when the twin succeeds, [`settle`] completes it from the cache instead of training it a
    /// second time; when the twin fails for good, it is granted.
    pub async fn grant(
        &self,
        worker_id: &str,
        lease_duration: Duration,
    ) -> StoreResult<Option<Grant>> {
        // N.B. a look without the write lock first: most polls find nothing (every waiter
        // wakes at each change), and then they need not queue behind the writers. A stage
        // readied after a look wakes the caller, who asks again (the lease route registers for
        // the wake-up before it calls).
        //
        // The looks take turns (FIFO), and the one that finds a stage keeps its turn until its
        // grant is committed: a change wakes every waiter at once, and 50 concurrent looks made
        // the one that would win wait for the other 49 on two cores (issue 19: ready -> grant
        // p50 4.4 ms, p99 9-10 ms with 50 workers).
        //
        // A poll that arrived before a look that found nothing began takes that look's answer:
        // it saw every commit before the poll arrived, and a later commit wakes the poll again.
        // Otherwise the 50 woken by each change (a submit, a grant, a completion) read the same
        // nothing in turn, and took the cores from the next submit and grant.
        let arrived = Instant::now();
        let mut look = self.lookers.lock().await;
        if look.is_some_and(|empty_look| empty_look >= arrived) {
            return Ok(None);
        }
        let began = Instant::now();
        let Some(Ready {
            placed: placed_ready,
        }) = ready_now(&self.pool).await?
        else {
            *look = Some(began);
            return Ok(None);
        };
        let turn = self.turn().await;
        let now = now_ms();
        let lease_id = new_id();
        let mut tx = self.write_in(turn).await?;
        // N.B. a worker never registered (impossible behind the API) has no facts: it meets
        // only stages without requirements.
        let facts = seen_facts(&mut tx, worker_id, now)
            .await?
            .unwrap_or_default();
        // N.B. when the look saw no ready stage with requirements, none is looked for: that
        // statement is a round trip on PostgreSQL (issue 19: grant latency). One readied since
        // the look woke this poll (it registered before it called), so it looks again.
        let placed = if placed_ready {
            first_placed_stage(&mut tx, now, &facts).await?
        } else {
            None
        };
        let claimed = sqlx::query_as::<_, Claimed>(&format!(
            "UPDATE stages
                 SET status = 'running', attempt = attempt + 1, current_lease = $1,
                     started_at = COALESCE(started_at, $2), last_error = NULL
                 WHERE status = 'queued' AND id = (
                     SELECT s.id FROM stages s JOIN chains c ON c.id = s.chain_id
                     WHERE {} AND (s.requires IS NULL OR s.id = $3)
                     ORDER BY c.id, s.position
                     LIMIT 1{})
                 RETURNING id, chain_id, attempt, name, kind, teacher, student, config,
                           cache_key,
                           (SELECT COUNT(*) FROM stage_deps d WHERE d.stage_id = stages.id)
                               AS dependencies,
                           (SELECT c.status FROM chains c WHERE c.id = stages.chain_id)
                               AS chain_status",
            ready("$2"),
            self.engine.skip_locked("s")
        ))
        .bind(&lease_id)
        .bind(now)
        .bind(placed)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(Claimed {
            id: stage_id,
            chain_id,
            attempt,
            name,
            kind,
            teacher,
            student,
            config,
            cache_key: stored_key,
            dependencies,
            chain_status,
        }) = claimed
        else {
            return Ok(None);
        };
        // N.B. the claim said what the stage depends on and its chain's status, so that a
        // first stage needs no statement for its inputs and none reads the chain again: each
        // is a round trip on PostgreSQL (issue 19: grant latency).
        let inputs = if dependencies > 0 {
            stage_inputs(&mut tx, &stage_id).await?
        } else {
            Vec::new()
        };
        // N.B. normally `settle` stored it already when the stage became ready; computing it
        // here too makes sure every stage a worker runs can serve the cache once it succeeds.
        let key = cache_key(kind, &teacher, student.as_deref(), &config, &inputs)?;
        if stored_key != key {
            sqlx::query("UPDATE stages SET cache_key = $2 WHERE id = $1")
                .bind(&stage_id)
                .bind(&key)
                .execute(&mut *tx)
                .await?;
        }
        // N.B. attempts only count up (the claim above), so the first attempt has no earlier
        // lease: nothing to resume from, no points or evaluations of redone work. It skips
        // their five statements, each a round trip on PostgreSQL (issue 19: grant latency).
        let earlier_leases = attempt > 1;
        let (resume_iteration, resume) = if earlier_leases {
            let learning: Vec<String> = kind
                .learners(&teacher, student.as_deref())
                .into_iter()
                .map(String::from)
                .collect();
            match resume_set(&mut tx, &stage_id, &learning).await? {
                Some((iteration, set)) => (Some(iteration), set),
                None => (None, Vec::new()),
            }
        } else {
            (None, Vec::new())
        };
        let expires_at = now + ms(lease_duration);
        sqlx::query(
            "INSERT INTO leases (id, stage_id, worker_id, attempt, status, granted_at, expires_at,
                                 resumed_from)
             VALUES ($1, $2, $3, $4, 'active', $5, $6, $7)",
        )
        .bind(&lease_id)
        .bind(&stage_id)
        .bind(worker_id)
        .bind(attempt)
        .bind(now)
        .bind(expires_at)
        .bind(resume_iteration)
        .execute(&mut *tx)
        .await?;
        if earlier_leases {
            let discarded = discard_redone(&mut tx, &stage_id, &lease_id, resume_iteration).await?;
            discard_redone_evaluations(&mut tx, &stage_id, &lease_id, resume_iteration).await?;
            if discarded > 0 {
                tracing::info!(stage = %stage_id, discarded, from = ?resume_iteration,
                               "points of redone work left the stage's series");
            }
        }
        let stage_config: icod_api::stage::StageConfig = serde_json::from_str(&config)
            .map_err(|e| StoreError::Corrupt(format!("stage {stage_id} config: {e}")))?;
        let init = stage_init(&mut tx, kind, &teacher, student.as_deref(), &stage_config).await?;
        // N.B. lineage names exactly what the worker is told to use, a checkpoint it starts a
        // model from included.
        let init_checkpoints = init
            .iter()
            .filter(|w| w.blob.starts_with("/api/v1/checkpoints/"))
            .map(|w| w.id.as_str());
        let consumed: Vec<&str> = inputs
            .iter()
            .chain(&resume)
            .map(|c| c.id.as_str())
            .chain(init_checkpoints)
            .collect();
        for c in consumed {
            sqlx::query(
                "INSERT INTO checkpoint_consumers (checkpoint_id, stage_id, lease_id)
                 VALUES ($1, $2, $3)",
            )
            .bind(c)
            .bind(&stage_id)
            .bind(&lease_id)
            .execute(&mut *tx)
            .await?;
        }
        let mut events = vec![EventBody::Stage {
            chain_id: chain_id.clone(),
            stage_id: stage_id.clone(),
            stage: name.clone(),
            status: StageStatus::Running,
            attempt,
            cached_from: None,
        }];
        events.extend(refresh_chain_from(&mut tx, &chain_id, chain_status).await?);
        // N.B. wakes no waiter: a grant takes a stage and readies none, though its events say
        // a chain runs (its chain was queued or running already). Each wake-up sets every long
        // poll looking once more, and on two cores the 50 polls of a fleet took the cores from
        // the next submit and grant (issue 19: grant latency). Other servers on a PostgreSQL
        // database still wake for it ([`crate::relay`] cannot tell), one look each.
        self.commit_then(tx, events, false).await?;
        let config = serde_json::from_str(&config)
            .map_err(|e| StoreError::Corrupt(format!("stage {stage_id} config: {e}")))?;
        Ok(Some(Grant {
            lease_id,
            stage_id,
            chain_id,
            stage: name,
            kind,
            teacher,
            student,
            attempt,
            expires_at,
            heartbeat_ms: ms(lease_duration / 3),
            config,
            inputs,
            resume_iteration,
            resume,
            init,
        }))
    }

    /// Extends a current lease, or ends it and answers `cancel` when its stage was canceled.
    pub async fn heartbeat(
        &self,
        lease_id: &str,
        caller_worker: &str,
        lease_duration: Duration,
    ) -> StoreResult<HeartbeatReply> {
        let now = now_ms();
        let mut tx = self.write().await?;
        let standing = standing(&mut tx, lease_id, caller_worker, now).await?;
        mark_seen(&mut tx, caller_worker, now).await?;
        let lease = match standing {
            Standing::Current(lease) => lease,
            Standing::Canceled(lease) => {
                lease.end(&mut tx, now).await?;
                tx.commit().await?;
                return Ok(HeartbeatReply {
                    cancel: true,
                    expires_at: None,
                });
            }
        };
        let expires_at = now + ms(lease_duration);
        lease.extend(&mut tx, expires_at).await?;
        tx.commit().await?;
        Ok(HeartbeatReply {
            cancel: false,
            expires_at: Some(expires_at),
        })
    }

    /// Ends the stage's training: the stage succeeds now, or once its queued evaluations are
    /// in (`evaluations::finish_if_evaluated`; until then it stays `running`, and the outcome
    /// says so). Completing again with the same lease answers with the stage's status then.
    pub async fn complete(&self, lease_id: &str, worker_id: &str) -> StoreResult<StageOutcome> {
        let now = now_ms();
        let mut tx = self.write().await?;
        let row: Option<(LeaseStatus, String, String, StageStatus)> = sqlx::query_as(
            "SELECT l.status, l.stage_id, l.worker_id, s.status
             FROM leases l JOIN stages s ON s.id = l.stage_id WHERE l.id = $1",
        )
        .bind(lease_id)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some((status, stage_id, holder, stage_status)) = &row {
            if holder == worker_id && *status == LeaseStatus::Completed {
                return Ok(StageOutcome {
                    stage_id: stage_id.clone(),
                    status: *stage_status,
                    not_before: None,
                });
            }
        }
        let lease = fence(&mut tx, lease_id, worker_id, now).await?;
        let stage_id = lease.stage_id().to_string();
        lease.complete(&mut tx, now).await?;
        let mut events = Vec::new();
        let finished = finish_if_evaluated(&mut tx, &stage_id, now, &mut events).await?;
        // N.B. a stage's success readies its dependents, if any, and its finished twins'
        // chains' (`settle`); most stages (every last stage, every bench stage) ready none.
        // A wake-up then set every long poll looking while the next submit was granted
        // (issue 19: grant latency), so the transaction asks first. Other servers on a
        // PostgreSQL database still wake for the success ([`crate::relay`] cannot tell).
        let wake = finished && ready_now(&mut *tx).await?.is_some();
        self.commit_then(tx, events, wake).await?;
        Ok(StageOutcome {
            stage_id,
            status: if finished {
                StageStatus::Succeeded
            } else {
                StageStatus::Running
            },
            not_before: None,
        })
    }

    /// Records a failure reported by the worker; see the module docs for the accounting.
    pub async fn fail(
        &self,
        lease_id: &str,
        worker_id: &str,
        retryable: bool,
        message: &str,
        backoff: (Duration, Duration),
    ) -> StoreResult<StageOutcome> {
        let now = now_ms();
        let mut tx = self.write().await?;
        let lease = fence(&mut tx, lease_id, worker_id, now).await?;
        let Failure {
            failures,
            max_attempts,
            backoff_ms,
        } = lease.fail(&mut tx, message, now).await?;
        let mut events: Vec<EventBody> = vec![];
        let outcome = if retryable && failures < max_attempts {
            // The chain's own `[retry] backoff_seconds` wins over the server's default.
            let (base, cap) = backoff;
            let base = backoff_ms.map_or(base, |b| Duration::from_millis(b.max(0) as u64));
            let factor = 1u32 << (failures - 1).clamp(0, 20) as u32;
            let delay = base.saturating_mul(factor).min(cap.max(base));
            let not_before = now + ms(delay);
            let changed = sqlx::query_as::<_, Changed>(&format!(
                "UPDATE stages SET status = 'queued', not_before = $2 WHERE id = $1 {CHANGED}"
            ))
            .bind(lease.stage_id())
            .bind(not_before)
            .fetch_one(&mut *tx)
            .await?;
            events.push(changed.into());
            StageOutcome {
                stage_id: lease.stage_id().to_string(),
                status: StageStatus::Queued,
                not_before: Some(not_before),
            }
        } else {
            let changed = sqlx::query_as::<_, Changed>(&format!(
                "UPDATE stages SET status = 'failed', finished_at = $2 WHERE id = $1 {CHANGED}"
            ))
            .bind(lease.stage_id())
            .bind(now)
            .fetch_one(&mut *tx)
            .await?;
            events.push(changed.into());
            StageOutcome {
                stage_id: lease.stage_id().to_string(),
                status: StageStatus::Failed,
                not_before: None,
            }
        };
        events.extend(refresh_chain(&mut tx, lease.chain_id()).await?);
        self.commit(tx, events).await?;
        Ok(outcome)
    }

    /// Ends every lease past its expiry and queues its stage again as a new attempt (without
    /// using up one). Returns how many stages were requeued.
    pub async fn expire_leases(&self) -> StoreResult<u64> {
        let now = now_ms();
        let mut tx = self.write().await?;
        let expired: Vec<(String, String)> = sqlx::query_as(
            "UPDATE leases SET status = 'expired', ended_at = $1,
                               reason = 'no heartbeat before expiry (worker lost)'
             WHERE status = 'active' AND expires_at <= $1
             RETURNING id, stage_id",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut requeued = 0;
        let mut events: Vec<EventBody> = vec![];
        for (lease_id, stage_id) in &expired {
            let changed = sqlx::query_as::<_, Changed>(&format!(
                "UPDATE stages SET status = 'queued', current_lease = NULL,
                                   last_error = 'lease ' || $2 || ' expired; requeued'
                 WHERE id = $1 AND status = 'running' AND current_lease = $2 {CHANGED}"
            ))
            .bind(stage_id)
            .bind(lease_id)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some(changed) = changed {
                requeued += 1;
                let chain_id = changed.chain_id.clone();
                events.push(changed.into());
                events.extend(refresh_chain(&mut tx, &chain_id).await?);
            }
        }
        self.commit(tx, events).await?;
        if !expired.is_empty() {
            tracing::info!(expired = expired.len(), requeued, "leases expired");
        }
        Ok(requeued)
    }

    /// A stage's leases (its attempts), in order.
    pub async fn stage_leases(&self, stage_id: &str) -> StoreResult<Vec<LeaseRecord>> {
        if !self.stage_exists(stage_id).await? {
            return Err(StoreError::not_found("stage", stage_id));
        }
        Ok(sqlx::query_as::<_, LeaseRecord>(
            "SELECT id, attempt, worker_id, status, granted_at, expires_at, ended_at, reason,
                    resumed_from
             FROM leases WHERE stage_id = $1 ORDER BY attempt",
        )
        .bind(stage_id)
        .fetch_all(&self.pool)
        .await?)
    }

    /// At start-up: every live lease gets one full lease period from now, so workers that kept
    /// training while the server was down can reconnect before their stage is requeued.
    pub async fn grant_grace(&self, lease_duration: Duration) -> StoreResult<u64> {
        let expires_at = now_ms() + ms(lease_duration);
        let done = sqlx::query("UPDATE leases SET expires_at = $1 WHERE status = 'active'")
            .bind(expires_at)
            .execute(&self.pool)
            .await?
            .rows_affected();
        Ok(done)
    }
}
