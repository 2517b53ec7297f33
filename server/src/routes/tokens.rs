use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::{delete, get};
use axum::Router;
use serde::Deserialize;
use uuid::Uuid;

use crate::auth::Admin;
use crate::error::{ApiResult, AppJson, AppPath};
use crate::state::AppState;
use crate::store::tokens::{NewToken, Role, TokenInfo};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/api/v1/tokens", get(list).post(create))
        .route("/api/v1/tokens/{id}", delete(revoke))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateToken {
    name: String,
    role: Role,
}

async fn create(
    State(state): State<AppState>,
    _: Admin,
    AppJson(req): AppJson<CreateToken>,
) -> ApiResult<(StatusCode, AppJson<NewToken>)> {
    let token = state.store.create_token(&req.name, req.role).await?;
    tracing::info!(id = %token.info.id, role = %token.info.role, "token created");
    Ok((StatusCode::CREATED, AppJson(token)))
}

async fn list(State(state): State<AppState>, _: Admin) -> ApiResult<AppJson<Vec<TokenInfo>>> {
    Ok(AppJson(state.store.list_tokens().await?))
}

async fn revoke(
    State(state): State<AppState>,
    _: Admin,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<TokenInfo>> {
    let token = state.store.revoke_token(&id.to_string()).await?;
    tracing::info!(id = %token.id, "token revoked");
    Ok(AppJson(token))
}
