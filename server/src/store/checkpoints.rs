//! Checkpoint metadata and lineage. The bytes live in the blob store (`crate::blobs`), named
//! by their sha256; a row here says which stage and attempt produced them and, through
//! `checkpoint_consumers`, which stages consumed them.

use icod_api::checkpoint::CheckpointKind;
use serde::{Deserialize, Serialize};
use sqlx::AnyConnection;

use super::fence::{fence, NewRow};
use super::{now_ms, Store, StoreError, StoreResult};

pub use icod_api::lease::Checkpoint;

/// The columns a [`Checkpoint`] is read from.
pub(crate) const CHECKPOINT_COLUMNS: &str =
    "id, stage_id, lease_id, attempt, kind, model, sha256, size, created_at, iteration";

#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Consumer {
    pub stage_id: String,
    pub lease_id: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CheckpointDetail {
    #[serde(flatten)]
    pub checkpoint: Checkpoint,
    /// The stages (and their leases) that took this checkpoint as an input or resumed from it.
    pub consumers: Vec<Consumer>,
}

/// What an upload is about to store; checked before the body is read and again, under the
/// write lock, before the row is written.
#[derive(Debug, Clone)]
pub struct NewCheckpoint<'a> {
    pub lease_id: &'a str,
    /// The worker uploading it, which must hold the lease.
    pub worker_id: &'a str,
    pub iteration: Option<i64>,
    pub kind: CheckpointKind,
    pub model: &'a str,
    pub sha256: &'a str,
    pub size: u64,
}

/// The inputs a stage consumes (see [`icod_api::lease::Grant::inputs`]). A dependency completed from the cache
/// hands on the outputs of the stage it reused (`cached_from`).
pub(crate) async fn stage_inputs(
    conn: &mut AnyConnection,
    stage_id: &str,
) -> StoreResult<Vec<Checkpoint>> {
    let candidates = sqlx::query_as::<_, Checkpoint>(&format!(
        "SELECT {} FROM stage_deps d
         JOIN stages p ON p.id = d.depends_on
         JOIN checkpoints c ON c.stage_id = COALESCE(p.cached_from, p.id)
         JOIN leases l ON l.id = c.lease_id AND l.status = 'completed'
         WHERE d.stage_id = $1 AND c.kind IN ('best', 'last')
         ORDER BY c.created_at DESC, c.id DESC",
        CHECKPOINT_COLUMNS
            .split(", ")
            .map(|c| format!("c.{c}"))
            .collect::<Vec<_>>()
            .join(", ")
    ))
    .bind(stage_id)
    .fetch_all(&mut *conn)
    .await?;
    let mut inputs: Vec<Checkpoint> = vec![];
    for kind in [CheckpointKind::Best, CheckpointKind::Last] {
        for c in candidates.iter().filter(|c| c.kind == kind) {
            if !inputs
                .iter()
                .any(|i| i.stage_id == c.stage_id && i.model == c.model)
            {
                inputs.push(c.clone());
            }
        }
    }
    Ok(inputs)
}

impl Store {
    /// Fails early (before any byte is read) for a stale lease or a model the stage does not
    /// train.
    pub async fn check_upload(
        &self,
        lease_id: &str,
        worker_id: &str,
        model: &str,
    ) -> StoreResult<()> {
        let mut conn = self.pool.acquire().await?;
        fence(&mut conn, lease_id, worker_id, now_ms())
            .await?
            .check_model(model)
    }

    /// Writes the checkpoint's row if the lease is still current. `publish` (which moves the
    /// verified blob to its content address) runs first, so a committed row always has its
    /// blob. It runs before the transaction, not inside it: in an object store it is a copy
    /// that may take seconds, and the write lock would hold every other writer that long. The
    /// route checked the lease before reading the body (`check_upload`); a lease that goes
    /// stale in between leaves a blob without a row, which is harmless (content-addressed:
    /// the next identical upload reuses it).
    pub async fn record_checkpoint(
        &self,
        new: NewCheckpoint<'_>,
        publish: impl std::future::Future<Output = std::io::Result<()>>,
    ) -> Result<Checkpoint, RecordError> {
        publish.await.map_err(RecordError::Publish)?;
        let now = now_ms();
        let mut tx = self.write().await?;
        let lease = fence(&mut tx, new.lease_id, new.worker_id, now).await?;
        let row = NewRow {
            kind: new.kind,
            model: new.model,
            sha256: new.sha256,
            size: new.size,
            iteration: new.iteration,
        };
        let checkpoint = lease.record_checkpoint(&mut tx, row, now).await?;
        tx.commit().await.map_err(StoreError::from)?;
        Ok(checkpoint)
    }

    pub async fn checkpoint(&self, id: &str) -> StoreResult<Checkpoint> {
        sqlx::query_as::<_, Checkpoint>(&format!(
            "SELECT {CHECKPOINT_COLUMNS} FROM checkpoints WHERE id = $1"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("checkpoint", id))
    }

    pub async fn checkpoint_detail(&self, id: &str) -> StoreResult<CheckpointDetail> {
        let checkpoint = self.checkpoint(id).await?;
        let consumers = sqlx::query_as::<_, Consumer>(
            "SELECT stage_id, lease_id FROM checkpoint_consumers WHERE checkpoint_id = $1
             ORDER BY lease_id",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?;
        Ok(CheckpointDetail {
            checkpoint,
            consumers,
        })
    }

    /// A stage's checkpoints, oldest first. For a stage completed from the cache, those of the
    /// stage it reused (their `stage_id` names that producer).
    pub async fn stage_checkpoints(&self, stage_id: &str) -> StoreResult<Vec<Checkpoint>> {
        Ok(sqlx::query_as::<_, Checkpoint>(&format!(
            "SELECT {CHECKPOINT_COLUMNS} FROM checkpoints
             WHERE stage_id = (SELECT COALESCE(cached_from, id) FROM stages WHERE id = $1)
             ORDER BY created_at, id"
        ))
        .bind(stage_id)
        .fetch_all(&self.pool)
        .await?)
    }
}

/// Why a checkpoint row was not written.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("moving the blob into place: {0}")]
    Publish(std::io::Error),
}

impl From<sqlx::Error> for RecordError {
    fn from(e: sqlx::Error) -> Self {
        RecordError::Store(StoreError::Db(e))
    }
}
