use axum::extract::State;
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::AnyRole;
use crate::error::{ApiError, ApiResult, AppJson, AppPath, AppQuery};
use crate::state::AppState;
use crate::store::checkpoints::Checkpoint;
use crate::store::leases::LeaseRecord;
use icod_api::views::MetricsReply;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(checkpoints))
        .routes(routes!(leases))
        .routes(routes!(metrics))
}

#[utoipa::path(
    get,
    path = "/api/v1/stages/{id}/checkpoints",
    tag = "stages",
    params(("id" = uuid::Uuid, Path, description = "The stage's id")),
    responses((status = 200, body = Vec<Checkpoint>), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn checkpoints(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<Vec<Checkpoint>>> {
    let id = id.to_string();
    if !state.store.stage_exists(&id).await? {
        return Err(ApiError::not_found("stage", id));
    }
    Ok(AppJson(state.store.stage_checkpoints(&id).await?))
}

/// The stage's leases, one per attempt, oldest first: who ran it, how each ended and which
/// iteration each continued from.
#[utoipa::path(
    get,
    path = "/api/v1/stages/{id}/leases",
    tag = "stages",
    params(("id" = uuid::Uuid, Path, description = "The stage's id")),
    responses((status = 200, body = Vec<LeaseRecord>), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn leases(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<Vec<LeaseRecord>>> {
    Ok(AppJson(state.store.stage_leases(&id.to_string()).await?))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct MetricsQuery {
    /// Comma-separated keys; absent = every key of the stage.
    keys: Option<String>,
    /// At most this many points per series (default 500; ≥ 2: the first and the last are
    /// always kept).
    #[param(minimum = 2, maximum = 100_000)]
    max_points: Option<usize>,
    /// One lease's own points instead of the stage's series, including those a later attempt
    /// discarded because it redid that work.
    lease: Option<Uuid>,
}

const DEFAULT_POINTS: usize = 500;
const MAX_POINTS: usize = 100_000;

#[utoipa::path(
    get,
    path = "/api/v1/stages/{id}/metrics",
    tag = "stages",
    params(("id" = uuid::Uuid, Path, description = "The stage's id"), MetricsQuery),
    responses((status = 200, body = MetricsReply), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn metrics(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
    AppQuery(q): AppQuery<MetricsQuery>,
) -> ApiResult<AppJson<MetricsReply>> {
    let max_points = q.max_points.unwrap_or(DEFAULT_POINTS);
    if !(2..=MAX_POINTS).contains(&max_points) {
        return Err(ApiError::invalid(
            "max_points",
            format!("must be in 2..={MAX_POINTS}"),
        ));
    }
    let keys: Vec<String> = q
        .keys
        .as_deref()
        .unwrap_or("")
        .split(',')
        .map(str::trim)
        .filter(|k| !k.is_empty())
        .map(String::from)
        .collect();
    let id = id.to_string();
    let lease = q.lease.map(|l| l.to_string());
    let series = state
        .store
        .stage_metrics(&id, &keys, max_points, lease.as_deref())
        .await?;
    Ok(AppJson(MetricsReply {
        stage_id: id,
        series,
    }))
}
