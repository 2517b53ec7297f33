//! Who is looking at the dashboard: the login form that sets the `icod_token` cookie, logout,
//! and the [`Viewer`] / [`AdminViewer`] extractors the pages state in their signatures.
//!
//! A page asked for without a token (on a server without `--open-dashboard`) is refused with
//! 401 and the login form in place of the page, so the address the reader wanted is kept.

use axum::extract::{FromRequestParts, Query, State};
use axum::http::header::{LOCATION, SET_COOKIE};
use axum::http::request::Parts;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Form;
use minijinja::context;
use serde::Deserialize;

use super::view::{page_error, render};
use crate::auth::{caller_if_any, cookie_encode, OPEN_READER, TOKEN_COOKIE};
use crate::state::AppState;
use crate::store::tokens::{Caller, Role};

/// A reader of the dashboard: any live token, or nobody on an open dashboard.
pub struct Viewer(pub Caller);

impl Viewer {
    pub fn is_admin(&self) -> bool {
        self.0.role == Role::Admin
    }

    /// Logged in with a token (not an anonymous reader of an open dashboard).
    pub fn logged_in(&self) -> bool {
        self.0.token_id != OPEN_READER
    }
}

/// A viewer holding an admin token: for cancel and retry.
pub struct AdminViewer(#[allow(dead_code)] pub Caller);

impl FromRequestParts<AppState> for Viewer {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Response> {
        let next = parts
            .uri
            .path_and_query()
            .map_or("/".to_string(), |p| p.to_string());
        match caller_if_any(parts, state).await {
            Ok(Some(caller)) => Ok(Viewer(caller)),
            Ok(None) => Err(login_page(
                StatusCode::UNAUTHORIZED,
                &next,
                Some("This dashboard needs a token: paste a reader or admin token."),
            )),
            Err(_) => Err(login_page(
                StatusCode::UNAUTHORIZED,
                &next,
                Some("Your token is not valid (unknown or revoked): log in again."),
            )),
        }
    }
}

impl FromRequestParts<AppState> for AdminViewer {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Response> {
        let viewer = Viewer::from_request_parts(parts, state).await?;
        if viewer.is_admin() {
            Ok(AdminViewer(viewer.0))
        } else {
            Err(page_error(
                StatusCode::FORBIDDEN,
                &format!(
                    "This needs an admin token; you are {}. Log in with an admin token to act.",
                    if viewer.logged_in() {
                        format!("logged in as a {}", viewer.0.role.as_str())
                    } else {
                        "reading without a token".to_string()
                    }
                ),
            ))
        }
    }
}

fn login_page(status: StatusCode, next: &str, message: Option<&str>) -> Response {
    render(
        status,
        "login.html",
        context! { next => safe_next(next), message => message },
    )
}

/// Only a path on this server: never another site (`//host`, `https://…`).
fn safe_next(next: &str) -> &str {
    if next.starts_with('/') && !next.starts_with("//") && !next.contains('\\') {
        next
    } else {
        "/"
    }
}

#[derive(Deserialize)]
pub struct NextQuery {
    next: Option<String>,
}

pub async fn login_form(Query(q): Query<NextQuery>) -> Response {
    login_page(StatusCode::OK, q.next.as_deref().unwrap_or("/"), None)
}

#[derive(Deserialize)]
pub struct LoginForm {
    token: String,
    #[serde(default)]
    next: String,
}

pub async fn login(State(state): State<AppState>, Form(form): Form<LoginForm>) -> Response {
    let secret = form.token.trim();
    if secret.is_empty() {
        return login_page(
            StatusCode::UNPROCESSABLE_ENTITY,
            &form.next,
            Some("token: paste a token (`icod token create`, or the admin token)."),
        );
    }
    match state.store.authenticate(secret).await {
        Ok(Some(caller)) => {
            tracing::info!(token = %caller.token_id, role = caller.role.as_str(), "dashboard login");
            let cookie = format!(
                "{TOKEN_COOKIE}={}; Path=/; HttpOnly; SameSite=Strict; Max-Age=2592000",
                cookie_encode(secret)
            );
            (
                StatusCode::SEE_OTHER,
                [
                    (SET_COOKIE, cookie),
                    (LOCATION, safe_next(&form.next).to_string()),
                ],
            )
                .into_response()
        }
        Ok(None) => login_page(
            StatusCode::UNAUTHORIZED,
            &form.next,
            Some("token: not a valid token (unknown or revoked)."),
        ),
        Err(e) => page_error(StatusCode::INTERNAL_SERVER_ERROR, &e.to_string()),
    }
}

pub async fn logout() -> Response {
    (
        StatusCode::SEE_OTHER,
        [
            (
                SET_COOKIE,
                format!("{TOKEN_COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0"),
            ),
            (LOCATION, "/".to_string()),
        ],
    )
        .into_response()
}
