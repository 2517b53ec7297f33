//! Bearer-token authentication and role checks, as extractors: a handler states the role it
//! needs in its signature (`Admin`, `WorkerRole`, `AnyRole`). Put the extractor before any body
//! extractor so an unauthenticated request is refused before its body is parsed.

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;

use crate::error::ApiError;
use crate::state::AppState;
use crate::store::tokens::{Caller, Role};

async fn caller(parts: &Parts, state: &AppState) -> Result<Caller, ApiError> {
    let header = parts
        .headers
        .get(AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .ok_or(ApiError::Unauthorized)?;
    let secret = header
        .strip_prefix("Bearer ")
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .ok_or(ApiError::Unauthorized)?;
    state
        .store
        .authenticate(secret)
        .await?
        .ok_or(ApiError::Unauthorized)
}

fn require(caller: Caller, needed: Role) -> Result<Caller, ApiError> {
    if caller.role == needed {
        Ok(caller)
    } else {
        Err(ApiError::Forbidden {
            needed: needed.as_str(),
            has: caller.role.as_str(),
        })
    }
}

/// An admin token: managing tokens and chains.
#[derive(Debug)]
pub struct Admin(pub Caller);

/// A worker token: the lease protocol. Admins are not workers: a worker's reports are fenced
/// by its lease, and mixing roles would blur who wrote what.
#[derive(Debug)]
pub struct WorkerRole(pub Caller);

/// Any live token: reading.
#[derive(Debug)]
pub struct AnyRole(pub Caller);

impl FromRequestParts<AppState> for Admin {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        require(caller(parts, state).await?, Role::Admin).map(Admin)
    }
}

impl FromRequestParts<AppState> for WorkerRole {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        require(caller(parts, state).await?, Role::Worker).map(WorkerRole)
    }
}

impl FromRequestParts<AppState> for AnyRole {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        caller(parts, state).await.map(AnyRole)
    }
}
