use axum::extract::State;
use axum::http::StatusCode;
use icod_api::spec::ChainSpec;
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::{Admin, AnyRole};
use crate::error::{ApiError, ApiResult, AppJson, AppPath, AppQuery};
use crate::state::AppState;
use crate::store::chains::{ChainDetail, ChainPage};
use icod_api::status::ChainStatus;
use icod_api::views::ChainWithReport;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list, create))
        .routes(routes!(detail))
        .routes(routes!(cancel))
        .routes(routes!(pause))
        .routes(routes!(resume))
        .routes(routes!(retry))
}

/// Validates with the wire contract's own `ChainSpec::validate` (the field it names is the
/// error's `field`), then stores the chain and its stages in one transaction.
#[utoipa::path(
    post,
    path = "/api/v1/chains",
    tag = "chains",
    request_body(content = Object, description = "A ChainSpec (`icod_api::spec::ChainSpec`) as JSON; admin only"),
    responses((status = 201, body = ChainDetail), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn create(
    State(state): State<AppState>,
    _: Admin,
    AppJson(spec): AppJson<ChainSpec>,
) -> ApiResult<(StatusCode, AppJson<ChainDetail>)> {
    spec.validate()
        .map_err(|e| ApiError::invalid(e.field, e.message))?;
    state.store.check_inits(&spec).await?;
    let id = state
        .store
        .create_chain(&spec, state.config.max_attempts)
        .await?;
    tracing::info!(%id, name = %spec.name, "chain submitted");
    Ok((
        StatusCode::CREATED,
        AppJson(state.store.chain_detail(&id).await?),
    ))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ListQuery {
    /// Only chains in this status.
    #[param(inline, value_type = Option<ChainStatus>)]
    status: Option<String>,
    /// Only chains whose spec carries this tag (`icod submit --tag`).
    tag: Option<String>,
    /// A page's `next_cursor`: the chains after it.
    cursor: Option<Uuid>,
    /// Chains per page (default 50).
    #[param(minimum = 1, maximum = 200)]
    limit: Option<u32>,
}

const MAX_PAGE: u32 = 200;

#[utoipa::path(
    get,
    path = "/api/v1/chains",
    tag = "chains",
    params(ListQuery),
    responses((status = 200, body = ChainPage), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn list(
    State(state): State<AppState>,
    _: AnyRole,
    AppQuery(q): AppQuery<ListQuery>,
) -> ApiResult<AppJson<ChainPage>> {
    if let Some(s) = &q.status {
        if s.parse::<ChainStatus>().is_err() {
            return Err(ApiError::invalid(
                "status",
                format!("must be one of {}", ChainStatus::names().join(", ")),
            ));
        }
    }
    if q.tag.as_deref() == Some("") {
        return Err(ApiError::invalid("tag", "must not be empty"));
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
            .list_chains(
                q.status.as_deref(),
                q.tag.as_deref(),
                cursor.as_deref(),
                limit,
            )
            .await?,
    ))
}

#[utoipa::path(
    get,
    path = "/api/v1/chains/{id}",
    tag = "chains",
    params(("id" = uuid::Uuid, Path, description = "The chain's id")),
    responses((status = 200, body = ChainWithReport), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn detail(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainWithReport>> {
    let detail = state.store.chain_detail(&id.to_string()).await?;
    let report = state.store.chain_report(&detail).await?;
    Ok(AppJson(ChainWithReport { detail, report }))
}

#[utoipa::path(
    post,
    path = "/api/v1/chains/{id}/cancel",
    tag = "chains",
    params(("id" = uuid::Uuid, Path, description = "The chain's id")),
    responses((status = 200, body = ChainDetail), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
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

#[utoipa::path(
    post,
    path = "/api/v1/chains/{id}/pause",
    tag = "chains",
    params(("id" = uuid::Uuid, Path, description = "The chain's id")),
    responses((status = 200, body = ChainDetail), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn pause(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    let id = id.to_string();
    state.store.pause_chain(&id).await?;
    Ok(AppJson(state.store.chain_detail(&id).await?))
}

#[utoipa::path(
    post,
    path = "/api/v1/chains/{id}/resume",
    tag = "chains",
    params(("id" = uuid::Uuid, Path, description = "The chain's id")),
    responses((status = 200, body = ChainDetail), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn resume(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    let id = id.to_string();
    state.store.resume_chain(&id).await?;
    Ok(AppJson(state.store.chain_detail(&id).await?))
}

#[utoipa::path(
    post,
    path = "/api/v1/chains/{id}/retry",
    tag = "chains",
    params(("id" = uuid::Uuid, Path, description = "The chain's id")),
    responses((status = 200, body = ChainDetail), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn retry(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<ChainDetail>> {
    let id = id.to_string();
    let n = state.store.retry_chain(&id).await?;
    tracing::info!(%id, stages = n, "failed stages requeued");
    Ok(AppJson(state.store.chain_detail(&id).await?))
}
