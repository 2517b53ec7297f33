use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::Admin;
use crate::error::{ApiResult, AppJson, AppPath};
use crate::state::AppState;
use crate::store::tokens::{NewToken, Role, TokenInfo};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list, create))
        .routes(routes!(revoke))
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct CreateToken {
    /// For people; 1-128 characters, surrounding whitespace trimmed (so not blank).
    #[schema(min_length = 1, max_length = 128, pattern = r"\S")]
    name: String,
    role: Role,
}

#[utoipa::path(
    post,
    path = "/api/v1/tokens",
    tag = "tokens",
    request_body(content = CreateToken),
    responses((status = 201, body = NewToken), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn create(
    State(state): State<AppState>,
    _: Admin,
    AppJson(req): AppJson<CreateToken>,
) -> ApiResult<(StatusCode, AppJson<NewToken>)> {
    let token = state.store.create_token(&req.name, req.role).await?;
    tracing::info!(id = %token.info.id, role = %token.info.role, "token created");
    Ok((StatusCode::CREATED, AppJson(token)))
}

#[utoipa::path(
    get,
    path = "/api/v1/tokens",
    tag = "tokens",
    responses((status = 200, body = Vec<TokenInfo>), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn list(State(state): State<AppState>, _: Admin) -> ApiResult<AppJson<Vec<TokenInfo>>> {
    Ok(AppJson(state.store.list_tokens().await?))
}

#[utoipa::path(
    delete,
    path = "/api/v1/tokens/{id}",
    tag = "tokens",
    params(("id" = uuid::Uuid, Path, description = "The token's id")),
    responses((status = 200, body = TokenInfo), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn revoke(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<TokenInfo>> {
    let token = state.store.revoke_token(&id.to_string()).await?;
    tracing::info!(id = %token.id, "token revoked");
    Ok(AppJson(token))
}
