//! Reports on a lease. Each is fenced in the store: a lease that is not current gets 409 and
//! nothing it sent is stored; a lease of another worker (the caller is named by its
//! `Icod-Worker-Key`) gets 403, and its holder is not disturbed.

use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use icod_api::checkpoint::CheckpointKind;
use serde::{Deserialize, Serialize};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::WorkerCaller;
use crate::error::{ApiError, ApiResult, AppJson, AppPath, AppQuery};
use crate::routes::checkpoints::{check_announced_sha256, receive_for_lease, LeaseUpload};
use crate::state::AppState;
use crate::store::checkpoints::{Checkpoint, NewCheckpoint};
use crate::store::leases::{HeartbeatReply, StageOutcome};
use crate::store::metrics::Point;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(heartbeat))
        .routes(routes!(metrics))
        .routes(routes!(complete))
        .routes(routes!(fail))
        .routes(routes!(checkpoint))
}

#[utoipa::path(
    post,
    path = "/api/v1/leases/{id}/heartbeat",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The lease's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the lease's holder may use it")),
    responses((status = 200, body = HeartbeatReply), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn heartbeat(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<HeartbeatReply>> {
    Ok(AppJson(
        state
            .store
            .heartbeat(
                &id.to_string(),
                &worker.worker_id,
                state.config.lease_duration,
            )
            .await?,
    ))
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct MetricsBatch {
    #[schema(max_items = 10_000)]
    points: Vec<Point>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
struct Stored {
    /// Points new to this lease; a point it already stored (a resent batch) is not counted.
    stored: usize,
}

const MAX_POINTS: usize = 10_000;
const MAX_KEY: usize = 128;

fn valid_key(key: &str) -> bool {
    (1..=MAX_KEY).contains(&key.len())
        && key
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'/' | b'-' | b':'))
}

#[utoipa::path(
    post,
    path = "/api/v1/leases/{id}/metrics",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The lease's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the lease's holder may use it")),
    request_body(content = MetricsBatch),
    responses((status = 200, body = Stored), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn metrics(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
    AppJson(batch): AppJson<MetricsBatch>,
) -> ApiResult<AppJson<Stored>> {
    if batch.points.len() > MAX_POINTS {
        return Err(ApiError::invalid(
            "points",
            format!("at most {MAX_POINTS} points per batch"),
        ));
    }
    for (i, p) in batch.points.iter().enumerate() {
        if !valid_key(&p.key) {
            return Err(ApiError::invalid(
                format!("points[{i}].key"),
                format!("keys are 1-{MAX_KEY} letters, digits or _ . / - :"),
            ));
        }
        if !p.value.is_finite() {
            return Err(ApiError::invalid(
                format!("points[{i}].value"),
                "must be finite",
            ));
        }
        if p.iteration < 0 {
            return Err(ApiError::invalid(
                format!("points[{i}].iteration"),
                "must be ≥ 0",
            ));
        }
    }
    let stored = state
        .store
        .insert_metrics(&id.to_string(), &worker.worker_id, &batch.points)
        .await?;
    Ok(AppJson(Stored { stored }))
}

/// Idempotent: completing again with the same lease answers the same and changes nothing.
#[utoipa::path(
    post,
    path = "/api/v1/leases/{id}/complete",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The lease's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the lease's holder may use it")),
    responses((status = 200, body = StageOutcome), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn complete(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<StageOutcome>> {
    let outcome = state
        .store
        .complete(&id.to_string(), &worker.worker_id)
        .await?;
    tracing::info!(lease = %id, stage = %outcome.stage_id, "stage succeeded");
    Ok(AppJson(outcome))
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct Failure {
    /// Worth another attempt (a transient fault) rather than a stage that cannot succeed.
    retryable: bool,
    /// At most 4096 bytes of UTF-8; 1024 characters always fit.
    #[schema(max_length = 1024)]
    message: String,
}

const MAX_MESSAGE: usize = 4096;

/// Refuses a failure message longer than [`MAX_MESSAGE`] bytes (a lease's or an evaluation's).
pub(super) fn check_message(message: &str) -> ApiResult<()> {
    if message.len() > MAX_MESSAGE {
        return Err(ApiError::invalid(
            "message",
            format!("at most {MAX_MESSAGE} bytes"),
        ));
    }
    Ok(())
}

#[utoipa::path(
    post,
    path = "/api/v1/leases/{id}/fail",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The lease's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the lease's holder may use it")),
    request_body(content = Failure),
    responses((status = 200, body = StageOutcome), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn fail(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
    AppJson(f): AppJson<Failure>,
) -> ApiResult<AppJson<StageOutcome>> {
    check_message(&f.message)?;
    let c = &state.config;
    let outcome = state
        .store
        .fail(
            &id.to_string(),
            &worker.worker_id,
            f.retryable,
            &f.message,
            (c.retry_backoff, c.max_backoff),
        )
        .await?;
    tracing::warn!(lease = %id, stage = %outcome.stage_id, status = %outcome.status,
                   message = %f.message, "stage attempt failed");
    Ok(AppJson(outcome))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct CheckpointQuery {
    #[param(inline)]
    kind: CheckpointKind,
    /// The model the checkpoint holds: one the stage trains (a model name of the spec).
    #[param(pattern = "^[A-Za-z0-9_-]{1,32}$")]
    model: String,
    /// The body's sha256, 64 lowercase hex digits.
    #[param(pattern = "^[0-9a-f]{64}$")]
    sha256: String,
    /// The training iteration the checkpoint was written at (0 = before training). Resume
    /// checkpoints need it: a new attempt continues from the newest iteration every model of
    /// the stage has one of.
    #[param(minimum = 0)]
    iteration: Option<i64>,
}

/// Streams the body to a temp file while hashing it; stores it only when the hash matches the
/// announced one and the lease is still current at the end of the upload. The model must be
/// one the stage trains (checked in the store), which also keeps `../` and friends out.
#[utoipa::path(
    put,
    path = "/api/v1/leases/{id}/checkpoints",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The lease's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the lease's holder may use it"), CheckpointQuery),
    request_body(content = crate::routes::openapi::Bytes, content_type = "application/octet-stream", description = "The checkpoint's bytes, streamed; they must hash to `sha256`"),
    responses((status = 201, body = Checkpoint), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn checkpoint(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
    AppQuery(q): AppQuery<CheckpointQuery>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<(StatusCode, AppJson<Checkpoint>)> {
    let lease_id = id.to_string();
    check_announced_sha256(&q.sha256)?;
    if q.iteration.is_some_and(|i| i < 0) {
        return Err(ApiError::invalid("iteration", "must be ≥ 0"));
    }
    if matches!(q.kind, CheckpointKind::Resume) && q.iteration.is_none() {
        return Err(ApiError::invalid(
            "iteration",
            "a resume checkpoint needs the iteration it was written at",
        ));
    }
    let up = LeaseUpload {
        lease_id: &lease_id,
        worker_id: &worker.worker_id,
        model: &q.model,
        sha256: &q.sha256,
        what: "checkpoint",
    };
    let mut received = receive_for_lease(&state, &headers, body, up).await?;
    let sha256 = received.sha256.clone();
    let new = NewCheckpoint {
        lease_id: &lease_id,
        worker_id: &worker.worker_id,
        iteration: q.iteration,
        kind: q.kind,
        model: &q.model,
        sha256: &sha256,
        size: received.size,
    };
    let blobs = state.blobs.clone();
    let checkpoint = state
        .store
        .record_checkpoint(new, blobs.publish(&mut received))
        .await?;
    tracing::info!(id = %checkpoint.id, sha256 = %checkpoint.sha256, kind = %checkpoint.kind,
                   size = checkpoint.size, "checkpoint stored");
    Ok((StatusCode::CREATED, AppJson(checkpoint)))
}
