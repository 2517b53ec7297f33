use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::{get, post};
use axum::Router;
use icod_api::spec::ChainSpec;
use serde::Deserialize;
use uuid::Uuid;

use crate::auth::{Admin, AnyRole};
use crate::error::{ApiError, ApiResult, AppJson, AppPath, AppQuery};
use crate::state::AppState;
use crate::store::chains::{ChainDetail, ChainPage, CHAIN_STATUSES};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/api/v1/chains", get(list).post(create))
        .route("/api/v1/chains/{id}", get(detail))
        .route("/api/v1/chains/{id}/cancel", post(cancel))
        .route("/api/v1/chains/{id}/pause", post(pause))
        .route("/api/v1/chains/{id}/resume", post(resume))
        .route("/api/v1/chains/{id}/retry", post(retry))
}

/// Validates with the wire contract's own `ChainSpec::validate` (the field it names is the
/// error's `field`), then stores the chain and its stages in one transaction.
async fn create(
    State(state): State<AppState>,
    _: Admin,
    AppJson(spec): AppJson<ChainSpec>,
) -> ApiResult<(StatusCode, AppJson<ChainDetail>)> {
    spec.validate()
        .map_err(|e| ApiError::invalid(e.field, e.message))?;
    let id = state
        .store
        .create_chain(&spec, state.config.max_attempts)
        .await?;
    tracing::info!(%id, name = %spec.name, "chain submitted");
    state.ready.notify_waiters();
    Ok((
        StatusCode::CREATED,
        AppJson(state.store.chain_detail(&id).await?),
    ))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    status: Option<String>,
    cursor: Option<Uuid>,
    limit: Option<u32>,
}

const MAX_PAGE: u32 = 200;

async fn list(
    State(state): State<AppState>,
    _: AnyRole,
    AppQuery(q): AppQuery<ListQuery>,
) -> ApiResult<AppJson<ChainPage>> {
    if let Some(s) = &q.status {
        if !CHAIN_STATUSES.contains(&s.as_str()) {
            return Err(ApiError::invalid(
                "status",
                format!("must be one of {}", CHAIN_STATUSES.join(", ")),
            ));
        }
    }
    let limit = q.limit.unwrap_or(50);
    if !(1..=MAX_PAGE).contains(&limit) {
        return Err(ApiError::invalid(
            "limit",
            format!("must be in 1..={MAX_PAGE}"),
        ));
    }
    let cursor = q.cursor.map(|c| c.to_string());
    Ok(AppJson(
        state
            .store
            .list_chains(q.status.as_deref(), cursor.as_deref(), limit)
            .await?,
    ))
}

async fn detail(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    Ok(AppJson(state.store.chain_detail(&id.to_string()).await?))
}

async fn cancel(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    let id = id.to_string();
    state.store.cancel_chain(&id).await?;
    tracing::info!(%id, "chain canceled");
    Ok(AppJson(state.store.chain_detail(&id).await?))
}

async fn pause(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    let id = id.to_string();
    state.store.pause_chain(&id).await?;
    Ok(AppJson(state.store.chain_detail(&id).await?))
}

async fn resume(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    let id = id.to_string();
    state.store.resume_chain(&id).await?;
    state.ready.notify_waiters();
    Ok(AppJson(state.store.chain_detail(&id).await?))
}

async fn retry(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    let id = id.to_string();
    let n = state.store.retry_chain(&id).await?;
    tracing::info!(%id, stages = n, "failed stages requeued");
    state.ready.notify_waiters();
    Ok(AppJson(state.store.chain_detail(&id).await?))
}
