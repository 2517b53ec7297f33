use axum::extract::State;
use axum::routing::get;
use axum::Router;
use serde_json::{json, Value};

use crate::error::{ApiResult, AppJson};
use crate::state::AppState;

pub fn router() -> Router<AppState> {
    Router::new().route("/healthz", get(healthz))
}

/// Up and able to reach its database; needs no token.
async fn healthz(State(state): State<AppState>) -> ApiResult<AppJson<Value>> {
    sqlx::query("SELECT 1")
        .execute(&state.store.pool)
        .await
        .map_err(crate::store::StoreError::from)?;
    Ok(AppJson(json!({ "status": "ok" })))
}
