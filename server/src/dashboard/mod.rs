//! The web dashboard at `/`: server-rendered pages (minijinja templates compiled into the
//! binary), live over the SSE stream `/api/v1/events`, with learning curves drawn in the
//! browser by uPlot (vendored under `web/assets/vendor/uplot`, MIT) from the API's
//! downsampled series. Nothing to build on a fresh machine: templates and assets are
//! `include_str!`ed.
//!
//! Pages read with any token (the `icod_token` cookie the login form sets) or none on an open
//! dashboard; cancel and retry need an admin token. See [`session`].

mod assets;
mod pages;
mod session;
mod view;

use std::sync::OnceLock;

use axum::routing::{get, post};
use axum::Router;
use minijinja::Environment;

use crate::state::AppState;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(pages::chains))
        .route("/chains/{id}", get(pages::chain))
        .route("/chains/{id}/{verb}", post(pages::act))
        .route("/workers", get(pages::workers))
        .route("/compare", get(pages::compare))
        .route("/login", get(session::login_form).post(session::login))
        .route("/logout", post(session::logout))
        .route("/assets/{file}", get(assets::asset))
}

/// The templates, parsed once.
fn templates() -> &'static Environment<'static> {
    static ENV: OnceLock<Environment<'static>> = OnceLock::new();
    ENV.get_or_init(|| {
        let mut env = Environment::new();
        for (name, source) in [
            (
                "base.html",
                include_str!("../../../web/templates/base.html"),
            ),
            (
                "login.html",
                include_str!("../../../web/templates/login.html"),
            ),
            (
                "chains.html",
                include_str!("../../../web/templates/chains.html"),
            ),
            (
                "chain.html",
                include_str!("../../../web/templates/chain.html"),
            ),
            (
                "workers.html",
                include_str!("../../../web/templates/workers.html"),
            ),
            (
                "compare.html",
                include_str!("../../../web/templates/compare.html"),
            ),
        ] {
            env.add_template(name, source)
                .unwrap_or_else(|e| panic!("template {name}: {e}"));
        }
        view::register_filters(&mut env);
        env
    })
}
