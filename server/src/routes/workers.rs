use std::time::Duration;

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::{AnyRole, WorkerCaller, WorkerRole};
use crate::error::{ApiError, ApiResult, AppJson, AppPath, AppQuery};
use crate::state::AppState;
use crate::store::workers::{Registered, Worker, WorkerInfo};
use icod_api::evaluation::Assignment;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(register))
        .routes(routes!(list))
        .routes(routes!(lease))
}

#[utoipa::path(
    post,
    path = "/api/v1/workers/register",
    tag = "workers",
    request_body(content = WorkerInfo),
    responses((status = 201, body = Registered), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn register(
    State(state): State<AppState>,
    WorkerRole(caller): WorkerRole,
    AppJson(req): AppJson<WorkerInfo>,
) -> ApiResult<(StatusCode, AppJson<Registered>)> {
    let registered = state.store.register_worker(&req, &caller.token_id).await?;
    let w = &registered.worker;
    tracing::info!(id = %w.id, name = %w.name, "worker registered");
    Ok((StatusCode::CREATED, AppJson(registered)))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct LeaseQuery {
    /// Seconds to wait for a ready stage (default 20; clamped to the server's maximum).
    #[param(minimum = 0)]
    wait: Option<u64>,
    /// Whether this worker also scores candidate checkpoints: an evaluation, when one is
    /// queued, is then handed out before any stage (it finishes a stage others wait on).
    evaluations: Option<bool>,
}

/// The registered workers, most recently seen first (any token).
#[utoipa::path(
    get,
    path = "/api/v1/workers",
    tag = "workers",
    responses((status = 200, body = Vec<Worker>), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn list(State(state): State<AppState>, _: AnyRole) -> ApiResult<AppJson<Vec<Worker>>> {
    Ok(AppJson(state.store.workers().await?))
}

const DEFAULT_WAIT: Duration = Duration::from_secs(20);

/// How often a long poll looks again without being woken: a backoff ending wakes nobody.
const RECHECK: Duration = Duration::from_secs(1);

/// Long-polls for work: 200 with a stage's grant (or, for a worker asking with
/// `evaluations=true`, an evaluation's, under `evaluation`), or 204 when none became ready
/// within `wait`.
#[utoipa::path(
    post,
    path = "/api/v1/workers/{id}/lease",
    tag = "workers",
    params(("id" = uuid::Uuid, Path, description = "The worker's id"), ("Icod-Worker-Key" = String, Header, description = "The key this worker's registration returned"), LeaseQuery),
    responses((status = 200, description = "A stage or an evaluation was granted", body = Assignment), (status = 204, description = "No stage became ready within `wait` seconds"), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn lease(
    State(state): State<AppState>,
    caller: WorkerCaller,
    AppPath(id): AppPath<Uuid>,
    AppQuery(q): AppQuery<LeaseQuery>,
) -> ApiResult<Response> {
    let worker_id = id.to_string();
    if caller.worker_id != worker_id {
        return Err(ApiError::NotThisWorker(format!(
            "Icod-Worker-Key belongs to worker {}: a worker leases only as itself",
            caller.worker_id
        )));
    }
    let wait = q
        .wait
        .map(Duration::from_secs)
        .unwrap_or(DEFAULT_WAIT)
        .min(state.config.max_lease_wait);
    let deadline = tokio::time::Instant::now() + wait;
    loop {
        // N.B. register interest before looking, so a wake-up between the look and the wait
        // is not lost.
        let notified = state.store.ready.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        if q.evaluations == Some(true) {
            if let Some(evaluation) = state
                .store
                .grant_evaluation(&worker_id, state.config.lease_duration)
                .await?
            {
                tracing::info!(evaluation = %evaluation.id, stage = %evaluation.stage,
                               model = %evaluation.model, iteration = evaluation.iteration,
                               split = %evaluation.split, worker = %worker_id,
                               "evaluation leased");
                return Ok(AppJson(Assignment::Evaluation { evaluation }).into_response());
            }
        }
        if let Some(grant) = state
            .store
            .grant(&worker_id, state.config.lease_duration)
            .await?
        {
            tracing::info!(lease = %grant.lease_id, stage = %grant.stage, attempt = grant.attempt,
                           worker = %worker_id, "stage leased");
            return Ok(AppJson(grant).into_response());
        }
        let now = tokio::time::Instant::now();
        if now >= deadline {
            state.store.worker_seen(&worker_id).await?;
            return Ok(StatusCode::NO_CONTENT.into_response());
        }
        let nap = (deadline - now).min(RECHECK);
        tokio::select! {
            _ = &mut notified => {}
            _ = tokio::time::sleep(nap) => {}
            _ = state.shutdown.cancelled() => return Ok(StatusCode::NO_CONTENT.into_response()),
        }
    }
}
