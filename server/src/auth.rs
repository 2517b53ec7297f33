//! Token authentication and role checks, as extractors: a handler states the role it needs in
//! its signature (`Admin`, `WorkerRole`, `AnyRole`). Put the extractor before any body
//! extractor so an unauthenticated request is refused before its body is parsed.
//!
//! A token comes as `Authorization: Bearer …` (the CLI, workers) or as the dashboard's
//! `icod_token` cookie, set by its login form (SameSite=Strict, so another site's page cannot
//! act with it). A server started with `--open-dashboard` (loopback only) lets requests
//! without any token read as [`OPEN_READER`].

use axum::extract::FromRequestParts;
use axum::http::header::{AUTHORIZATION, COOKIE};
use axum::http::request::Parts;

use crate::error::ApiError;
use crate::state::AppState;
use crate::store::tokens::{Caller, Role};

/// The dashboard's session cookie: the token's secret itself.
pub const TOKEN_COOKIE: &str = "icod_token";

/// The token id of an anonymous reader on an open dashboard.
pub const OPEN_READER: &str = "open-dashboard";

/// The secret a request carries: the bearer header first, else the dashboard cookie.
pub fn secret_of(parts: &Parts) -> Option<String> {
    if let Some(header) = parts.headers.get(AUTHORIZATION) {
        return header
            .to_str()
            .ok()?
            .strip_prefix("Bearer ")
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(String::from);
    }
    parts
        .headers
        .get_all(COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == TOKEN_COOKIE)
        .and_then(|(_, value)| cookie_decode(value.trim()))
        .filter(|s| !s.is_empty())
}

/// Who is asking: `Ok(None)` when the request carries no token (and the dashboard is not
/// open); a token that is unknown or revoked is refused.
pub async fn caller_if_any(parts: &Parts, state: &AppState) -> Result<Option<Caller>, ApiError> {
    match secret_of(parts) {
        Some(secret) => match state.store.authenticate(&secret).await? {
            Some(c) => Ok(Some(c)),
            None => Err(ApiError::Unauthorized),
        },
        None if state.config.open_dashboard => Ok(Some(Caller {
            token_id: OPEN_READER.to_string(),
            role: Role::Reader,
        })),
        None => Ok(None),
    }
}

async fn caller(parts: &Parts, state: &AppState) -> Result<Caller, ApiError> {
    caller_if_any(parts, state)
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

/// The header a registered worker identifies itself with on the lease poll and every lease
/// verb: the key its registration returned.
pub const WORKER_KEY_HEADER: &str = "icod-worker-key";

/// A worker token together with the registered worker calling with it, named by its
/// `Icod-Worker-Key`: who may use a lease. Workers sharing a token are still told apart.
#[derive(Debug)]
pub struct WorkerCaller {
    pub caller: Caller,
    pub worker_id: String,
}

impl FromRequestParts<AppState> for WorkerCaller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let WorkerRole(caller) = WorkerRole::from_request_parts(parts, state).await?;
        let key = parts
            .headers
            .get(WORKER_KEY_HEADER)
            .and_then(|v| v.to_str().ok())
            .map(str::trim)
            .filter(|k| !k.is_empty())
            .ok_or_else(|| ApiError::BadRequest {
                message: "the lease protocol needs the Icod-Worker-Key header that \
                          POST /api/v1/workers/register returned"
                    .into(),
                field: Some("Icod-Worker-Key".into()),
            })?;
        match state.store.worker_by_key(key).await? {
            None => Err(ApiError::not_found(
                "worker",
                "holding this Icod-Worker-Key",
            )),
            Some((_, token)) if token != caller.token_id => Err(ApiError::NotThisWorker(
                "Icod-Worker-Key: this worker was registered with another token".into(),
            )),
            Some((worker_id, _)) => Ok(WorkerCaller { caller, worker_id }),
        }
    }
}

/// Percent-encodes everything but unreserved characters, so any secret fits in a cookie.
pub fn cookie_encode(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-_.~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// The inverse of [`cookie_encode`]; `None` for a malformed value.
pub fn cookie_decode(s: &str) -> Option<String> {
    let mut out = Vec::with_capacity(s.len());
    let mut bytes = s.bytes();
    while let Some(b) = bytes.next() {
        if b == b'%' {
            let hex = [bytes.next()?, bytes.next()?];
            out.push(u8::from_str_radix(std::str::from_utf8(&hex).ok()?, 16).ok()?);
        } else {
            out.push(b);
        }
    }
    String::from_utf8(out).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn any_secret_survives_the_cookie() {
        for s in ["plain-token_1", "with space;and=signs,%", "ünï"] {
            let e = cookie_encode(s);
            assert!(!e.contains([' ', ';', ',', '=']), "{e}");
            assert_eq!(cookie_decode(&e).as_deref(), Some(s));
        }
        assert_eq!(cookie_decode("%zz"), None);
    }
}
