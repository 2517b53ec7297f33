//! Validation as its own jobs (`store::evaluations`): a training lease uploads candidate
//! checkpoints here, and the worker an evaluation was granted to (by the lease poll) fetches
//! its candidate, heartbeats, and reports its scores or its failure. Every verb of an
//! evaluation is fenced like a lease's: 403 for another worker's, 409 once it is not held.

use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use icod_api::evaluation::Scores;
use icod_api::lease::HeartbeatReply;
use icod_api::metric::SPLITS;
use icod_api::views::StageEvaluation;
use serde::{Deserialize, Serialize};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::WorkerCaller;
use crate::error::{ApiError, ApiResult, AppJson, AppPath, AppQuery};
use crate::routes::checkpoints::{
    blob_response, check_announced_sha256, receive_for_lease, LeaseUpload,
};
use crate::routes::leases::check_message;
use crate::state::AppState;
use crate::store::evaluations::NewCandidate;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(candidate))
        .routes(routes!(candidate_blob))
        .routes(routes!(heartbeat))
        .routes(routes!(result))
        .routes(routes!(fail))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct CandidateQuery {
    /// The model the candidate holds: one the stage trains.
    #[param(pattern = "^[A-Za-z0-9_-]{1,32}$")]
    model: String,
    /// The body's sha256, 64 lowercase hex digits.
    #[param(pattern = "^[0-9a-f]{64}$")]
    sha256: String,
    /// The training iteration the candidate was written at (0 = before training).
    #[param(minimum = 0)]
    iteration: i64,
    /// The validation splits to score it on, comma-separated: `val_seen`, `val_unseen`.
    #[param(pattern = "^(val_seen|val_unseen)(,(val_seen|val_unseen))?$")]
    splits: String,
}

/// What a candidate upload queued.
#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
struct Queued {
    /// The evaluations queued for it, one per split (none when it was sent before).
    evaluations: Vec<String>,
}

/// A candidate checkpoint of a current lease: stored like any checkpoint (streamed, verified
/// against `sha256`), then one evaluation per split is queued for an idle worker.
#[utoipa::path(
    put,
    path = "/api/v1/leases/{id}/candidates",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The lease's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the lease's holder may use it"), CandidateQuery),
    request_body(content = crate::routes::openapi::Bytes, content_type = "application/octet-stream", description = "The candidate's bytes, streamed; they must hash to `sha256`"),
    responses((status = 201, body = Queued), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn candidate(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
    AppQuery(q): AppQuery<CandidateQuery>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<(StatusCode, AppJson<Queued>)> {
    let lease_id = id.to_string();
    check_announced_sha256(&q.sha256)?;
    if q.iteration < 0 {
        return Err(ApiError::invalid("iteration", "must be ≥ 0"));
    }
    let mut splits: Vec<String> = Vec::new();
    for split in q.splits.split(',') {
        if !SPLITS.contains(&split) {
            return Err(ApiError::invalid(
                "splits",
                format!("{split:?} is not a validation split (one of {SPLITS:?})"),
            ));
        }
        if !splits.iter().any(|s| s == split) {
            splits.push(split.to_string());
        }
    }
    let up = LeaseUpload {
        lease_id: &lease_id,
        worker_id: &worker.worker_id,
        model: &q.model,
        sha256: &q.sha256,
        what: "candidate",
    };
    let mut received = receive_for_lease(&state, &headers, body, up).await?;
    let sha256 = received.sha256.clone();
    let new = NewCandidate {
        lease_id: &lease_id,
        worker_id: &worker.worker_id,
        model: &q.model,
        iteration: q.iteration,
        splits: &splits,
        sha256: &sha256,
        size: received.size,
    };
    let blobs = state.blobs.clone();
    let evaluations = state
        .store
        .record_candidate(new, blobs.publish(&mut received))
        .await?;
    tracing::info!(lease = %lease_id, model = %q.model, iteration = q.iteration,
                   queued = evaluations.len(), "candidate stored; evaluations queued");
    Ok((StatusCode::CREATED, AppJson(Queued { evaluations })))
}

/// The candidate checkpoint an evaluation scores (any worker: the bytes are no secret among
/// workers, and a retry may land on another one).
#[utoipa::path(
    get,
    path = "/api/v1/evaluations/{id}/checkpoint",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The evaluation's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned")),
    responses((status = 200, description = "The candidate's bytes; `x-icod-sha256` carries their hash", content_type = "application/octet-stream", body = crate::routes::openapi::Bytes), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn candidate_blob(
    State(state): State<AppState>,
    _: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<Response> {
    let (sha256, _) = state.store.evaluation_candidate(&id.to_string()).await?;
    blob_response(&state, &sha256).await
}

/// Extends the evaluation's hold; `cancel` when its chain or stage was canceled.
#[utoipa::path(
    post,
    path = "/api/v1/evaluations/{id}/heartbeat",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The evaluation's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the evaluation's holder may use it")),
    responses((status = 200, body = HeartbeatReply), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn heartbeat(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<HeartbeatReply>> {
    let reply = state
        .store
        .evaluation_heartbeat(
            &id.to_string(),
            &worker.worker_id,
            state.config.lease_duration,
        )
        .await?;
    Ok(AppJson(reply))
}

/// The candidate's scores on the evaluation's split: stored as the stage's validation points
/// at the candidate's iteration. The stage finishes when it was the last one it waited for.
#[utoipa::path(
    post,
    path = "/api/v1/evaluations/{id}/result",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The evaluation's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the evaluation's holder may use it")),
    request_body(content = Scores),
    responses((status = 200, body = StageEvaluation), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn result(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
    AppJson(scores): AppJson<Scores>,
) -> ApiResult<AppJson<StageEvaluation>> {
    if let Some(field) = scores.not_finite() {
        return Err(ApiError::invalid(field, "must be a finite number"));
    }
    if scores.episodes < 1 {
        return Err(ApiError::invalid("episodes", "must be ≥ 1"));
    }
    let evaluation = state
        .store
        .record_evaluation(&id.to_string(), &worker.worker_id, &scores)
        .await?;
    tracing::info!(evaluation = %id, model = %evaluation.model, iteration = evaluation.iteration,
                   split = %evaluation.split, sr = scores.sr, "evaluation scored");
    Ok(AppJson(evaluation))
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct EvaluationFailure {
    /// At most 4096 bytes of UTF-8; 1024 characters always fit.
    #[schema(max_length = 1024)]
    message: String,
}

/// The evaluation failed on this worker: it is queued again, or given up after repeated
/// failures (its stage then finishes without it).
#[utoipa::path(
    post,
    path = "/api/v1/evaluations/{id}/fail",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The evaluation's id"), ("Icod-Worker-Key" = String, Header, description = "The key the worker's registration returned: only the evaluation's holder may use it")),
    request_body(content = EvaluationFailure),
    responses((status = 200, body = StageEvaluation), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn fail(
    State(state): State<AppState>,
    worker: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
    AppJson(f): AppJson<EvaluationFailure>,
) -> ApiResult<AppJson<StageEvaluation>> {
    check_message(&f.message)?;
    let evaluation = state
        .store
        .fail_evaluation(&id.to_string(), &worker.worker_id, &f.message)
        .await?;
    tracing::warn!(evaluation = %id, status = %evaluation.status, message = %f.message,
                   "evaluation failed");
    Ok(AppJson(evaluation))
}
