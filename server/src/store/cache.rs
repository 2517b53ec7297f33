//! The stage cache: a ready stage whose cache key matches a stage that already succeeded is
//! completed at once, without a lease, reusing that stage's output checkpoints (docs/architecture.md:
//! chains that share a prefix share work).
//!
//! The key is a sha256 over the stage's kind and model names, its resolved config exactly as
//! stored, its input checkpoints' sha256, the dataset fingerprint and [`CODE_VERSION`]. It can
//! only be computed once the stage is ready (its inputs exist), so it is (re)computed by
//! [`settle`] for every ready stage and stored in `stages.cache_key`; [`Store::grant`] fills it
//! in for a stage it leases, so every stage that succeeds through a worker can serve others.
//!
//! A chain submitted with `cache = false` never takes outputs from the cache, but its stages
//! still get keys: what they produce is as valid as any other run, and serves later chains.
//!
//! Lineage: a stage completed from the cache points at the stage that produced the outputs in
//! `stages.cached_from`; its dependents take their inputs from that producer's checkpoints.
//!
//! [`Store::grant`]: super::Store::grant

use icod_api::spec::{DatasetSpec, StageKind};
use icod_api::stage::StageConfig;
use icod_api::status::StageStatus;
use sha2::{Digest, Sha256};
use sqlx::AnyConnection;

use super::chain_state::refresh_chain;
use super::checkpoints::{stage_inputs, Checkpoint};
use super::{now_ms, StoreError, StoreResult};
use crate::events::EventBody;

/// Part of every key: a server of another version may train differently, so its results are
/// not reused.
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// What identifies the data a stage trains on, or `None` when nothing does: an R2R directory
/// without a declared `fingerprint` may change on disk under the same path, so its stages are
/// never cached. A synthetic dataset is fully described by its spec (its canonical JSON).
pub(crate) fn dataset_fingerprint(dataset: &DatasetSpec) -> StoreResult<Option<String>> {
    Ok(match dataset {
        DatasetSpec::Synthetic(s) => Some(format!(
            "synthetic:{}",
            serde_json::to_string(s)
                .map_err(|e| StoreError::Corrupt(format!("dataset spec: {e}")))?
        )),
        DatasetSpec::R2r(r) => r
            .fingerprint
            .as_ref()
            .map(|f| format!("r2r:{}", f.to_lowercase())),
    })
}

/// The stage's cache key, or `None` when it is not cacheable (see [`dataset_fingerprint`]).
pub(crate) fn cache_key(
    kind: StageKind,
    teacher: &str,
    student: Option<&str>,
    config: &str,
    inputs: &[Checkpoint],
) -> StoreResult<Option<String>> {
    let parsed: StageConfig = serde_json::from_str(config)
        .map_err(|e| StoreError::Corrupt(format!("stage config does not read: {e}")))?;
    let Some(dataset) = dataset_fingerprint(&parsed.dataset)? else {
        return Ok(None);
    };
    // N.B. the model names are part of the key: checkpoints carry them, and a dependent stage
    // looks its inputs up by name.
    let mut inputs: Vec<(&str, &str)> = inputs
        .iter()
        .map(|c| (c.model.as_str(), c.sha256.as_str()))
        .collect();
    inputs.sort_unstable();
    // A JSON array is an unambiguous encoding of the parts (no separator can be forged).
    let canonical = serde_json::json!([
        "icod-stage-cache/1",
        CODE_VERSION,
        kind,
        teacher,
        student,
        config,
        inputs,
        dataset,
    ]);
    Ok(Some(hex::encode(Sha256::digest(canonical.to_string()))))
}

#[derive(sqlx::FromRow)]
struct Ready {
    id: String,
    chain_id: String,
    name: String,
    kind: StageKind,
    teacher: String,
    student: Option<String>,
    config: String,
    attempt: i64,
    cache_key: Option<String>,
    /// The chain's `cache` flag (0 or 1).
    cache: i64,
}

/// Which stages a write can have made ready or completable: the stages of the chains it
/// touched, and the queued stages elsewhere whose key is that of a stage it saw succeed.
#[derive(Debug, Clone, Default)]
pub(crate) struct Scope {
    pub chains: Vec<String>,
    pub cache_key: Option<String>,
}

impl Scope {
    /// The stages of one chain (a submission, a retry, a resume).
    pub fn chain(id: &str) -> Self {
        Scope {
            chains: vec![id.to_string()],
            cache_key: None,
        }
    }
}

/// The queued, ready stages of running or queued chains that `filter` (on `s`, binding `$1` to
/// `value`) selects and that are worth a look: keyless, or with a finished twin.
async fn ready_stages(
    conn: &mut AnyConnection,
    filter: &str,
    value: &str,
) -> StoreResult<Vec<Ready>> {
    Ok(sqlx::query_as::<_, Ready>(&format!(
        "SELECT s.id, s.chain_id, s.name, s.kind, s.teacher, s.student, s.config, s.attempt,
                s.cache_key, c.cache
         FROM stages s JOIN chains c ON c.id = s.chain_id
         WHERE {filter} AND s.status = 'queued' AND c.status IN ('queued', 'running')
           AND NOT EXISTS (
               SELECT 1 FROM stage_deps d JOIN stages p ON p.id = d.depends_on
               WHERE d.stage_id = s.id AND p.status != 'succeeded')
           -- N.B. a stage's key never changes once computed (its inputs are finished stages'
           -- outputs), so only keyless stages and those with a finished twin are worth a look.
           AND (s.cache_key IS NULL OR (c.cache = 1 AND EXISTS (
               SELECT 1 FROM stages t
               WHERE t.cache_key = s.cache_key AND t.status = 'succeeded' AND t.id != s.id)))
         ORDER BY c.id, s.position"
    ))
    .bind(value)
    .fetch_all(&mut *conn)
    .await?)
}

/// Computes and stores the cache key of every ready stage in `scope` and completes from the
/// cache those whose chain allows it and whose key matches a succeeded stage; repeats while
/// that makes more stages ready (in the chains of the stages it completed). Runs inside the
/// caller's write transaction; pushes the status changes onto `events`. Returns how many
/// stages were completed from the cache.
///
/// N.B. scoped, not over every queued stage of the server: a submission used to look at all
/// of them, so its cost grew with the chains waiting (issue 19: 8 ms per submit at 250 chains,
/// 42 ms at 1,500).
pub(crate) async fn settle(
    conn: &mut AnyConnection,
    events: &mut Vec<EventBody>,
    scope: Scope,
) -> StoreResult<u64> {
    let mut completed = 0;
    let mut chains = scope.chains;
    let key = scope.cache_key;
    loop {
        // N.B. one indexed query per chain (`stages_by_chain`) and one for the key's twins
        // (`stages_by_cache_key`): an OR of the two would scan every queued stage.
        let mut ready = Vec::new();
        for chain in &chains {
            ready.extend(ready_stages(conn, "s.chain_id = $1", chain).await?);
        }
        if let Some(key) = &key {
            for stage in ready_stages(conn, "s.cache_key = $1", key).await? {
                if !ready.iter().any(|r: &Ready| r.id == stage.id) {
                    ready.push(stage);
                }
            }
        }
        let mut progressed = false;
        for stage in ready {
            let inputs = stage_inputs(conn, &stage.id).await?;
            let key = cache_key(
                stage.kind,
                &stage.teacher,
                stage.student.as_deref(),
                &stage.config,
                &inputs,
            )?;
            if key != stage.cache_key {
                sqlx::query("UPDATE stages SET cache_key = $2 WHERE id = $1")
                    .bind(&stage.id)
                    .bind(&key)
                    .execute(&mut *conn)
                    .await?;
            }
            let (Some(key), 1) = (key, stage.cache) else {
                continue;
            };
            let source: Option<(String,)> = sqlx::query_as(
                "SELECT COALESCE(cached_from, id) FROM stages
                 WHERE cache_key = $1 AND status = 'succeeded' AND id != $2
                 ORDER BY finished_at, id LIMIT 1",
            )
            .bind(&key)
            .bind(&stage.id)
            .fetch_optional(&mut *conn)
            .await?;
            let Some((source,)) = source else {
                continue;
            };
            let now = now_ms();
            sqlx::query(
                "UPDATE stages SET status = 'succeeded', cached_from = $2, started_at = $3,
                                   finished_at = $3, not_before = 0, last_error = NULL
                 WHERE id = $1",
            )
            .bind(&stage.id)
            .bind(&source)
            .bind(now)
            .execute(&mut *conn)
            .await?;
            tracing::info!(stage = %stage.id, name = %stage.name, from = %source,
                           "stage completed from the cache");
            events.push(EventBody::Stage {
                chain_id: stage.chain_id.clone(),
                stage_id: stage.id,
                stage: stage.name,
                status: StageStatus::Succeeded,
                attempt: stage.attempt,
                cached_from: Some(source),
            });
            events.extend(refresh_chain(conn, &stage.chain_id).await?);
            if !chains.contains(&stage.chain_id) {
                chains.push(stage.chain_id.clone());
            }
            completed += 1;
            progressed = true;
        }
        if !progressed {
            return Ok(completed);
        }
    }
}
