//! The auth matrix: every route × {no token, reader, worker, admin}; plus revocation and the
//! first-start admin token.

use std::sync::Arc;

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use crate::helpers::*;

#[derive(Clone, Copy, PartialEq, Debug)]
enum Who {
    Nobody,
    Reader,
    Worker,
    Admin,
}

/// Who may call a route.
#[derive(Clone, Copy)]
enum Allowed {
    Everyone,
    AnyToken,
    Only(Who),
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_answers_401_without_a_token_and_403_for_the_wrong_role() {
    let app = spawn_app().await;
    let reader = app.token("reader").await;
    let worker = app.token("worker").await;
    // Registered, so the lease protocol's requests carry a valid Icod-Worker-Key.
    app.register(&worker, "auth-w").await;
    let chain = app.submit(spec("auth", &["L", "B"])).await;
    let chain_id = chain["id"].as_str().unwrap().to_string();
    let stage_id = chain["stages"][0]["id"].as_str().unwrap().to_string();
    let unknown = "0190a5a0-0000-7000-8000-000000000000";
    let sha = sha256_hex(b"x");
    use Allowed::*;
    use Method as M;
    let routes: Vec<(Method, String, Option<Value>, Allowed, StatusCode)> = vec![
        (M::GET, "/healthz".into(), None, Everyone, StatusCode::OK),
        (
            M::POST,
            "/api/v1/tokens".into(),
            Some(json!({"name": "n", "role": "reader"})),
            Only(Who::Admin),
            StatusCode::CREATED,
        ),
        (
            M::GET,
            "/api/v1/tokens".into(),
            None,
            Only(Who::Admin),
            StatusCode::OK,
        ),
        (
            M::DELETE,
            format!("/api/v1/tokens/{unknown}"),
            None,
            Only(Who::Admin),
            StatusCode::NOT_FOUND,
        ),
        (
            M::POST,
            "/api/v1/chains".into(),
            Some(spec("auth 2", &["L"])),
            Only(Who::Admin),
            StatusCode::CREATED,
        ),
        (
            M::GET,
            "/api/v1/chains".into(),
            None,
            AnyToken,
            StatusCode::OK,
        ),
        (
            M::GET,
            format!("/api/v1/chains/{chain_id}"),
            None,
            AnyToken,
            StatusCode::OK,
        ),
        (
            M::POST,
            format!("/api/v1/chains/{unknown}/cancel"),
            None,
            Only(Who::Admin),
            StatusCode::NOT_FOUND,
        ),
        (
            M::POST,
            format!("/api/v1/chains/{chain_id}/pause"),
            None,
            Only(Who::Admin),
            StatusCode::OK,
        ),
        (
            M::POST,
            format!("/api/v1/chains/{chain_id}/resume"),
            None,
            Only(Who::Admin),
            StatusCode::OK,
        ),
        (
            M::POST,
            format!("/api/v1/chains/{chain_id}/retry"),
            None,
            Only(Who::Admin),
            StatusCode::CONFLICT,
        ),
        (
            M::GET,
            "/api/v1/workers".into(),
            None,
            AnyToken,
            StatusCode::OK,
        ),
        (
            M::POST,
            "/api/v1/workers/register".into(),
            Some(json!({"name": "w"})),
            Only(Who::Worker),
            StatusCode::CREATED,
        ),
        (
            M::POST,
            format!("/api/v1/workers/{unknown}/lease?wait=0"),
            None,
            Only(Who::Worker),
            // A worker leases only as itself.
            StatusCode::FORBIDDEN,
        ),
        (
            M::POST,
            format!("/api/v1/leases/{unknown}/heartbeat"),
            None,
            Only(Who::Worker),
            StatusCode::NOT_FOUND,
        ),
        (
            M::POST,
            format!("/api/v1/leases/{unknown}/metrics"),
            Some(json!({"points": []})),
            Only(Who::Worker),
            StatusCode::NOT_FOUND,
        ),
        (
            M::POST,
            format!("/api/v1/leases/{unknown}/complete"),
            None,
            Only(Who::Worker),
            StatusCode::NOT_FOUND,
        ),
        (
            M::POST,
            format!("/api/v1/leases/{unknown}/fail"),
            Some(json!({"retryable": false, "message": "m"})),
            Only(Who::Worker),
            StatusCode::NOT_FOUND,
        ),
        (
            M::PUT,
            format!("/api/v1/leases/{unknown}/checkpoints?kind=best&model=L&sha256={sha}"),
            None,
            Only(Who::Worker),
            StatusCode::NOT_FOUND,
        ),
        (
            M::GET,
            format!("/api/v1/checkpoints/{unknown}"),
            None,
            AnyToken,
            StatusCode::NOT_FOUND,
        ),
        (
            M::GET,
            format!("/api/v1/checkpoints/{unknown}/blob"),
            None,
            AnyToken,
            StatusCode::NOT_FOUND,
        ),
        (
            M::GET,
            format!("/api/v1/stages/{stage_id}/checkpoints"),
            None,
            AnyToken,
            StatusCode::OK,
        ),
        (
            M::GET,
            format!("/api/v1/stages/{stage_id}/metrics"),
            None,
            AnyToken,
            StatusCode::OK,
        ),
        // N.B. `/api/v1/events` never ends its body; `observability` checks its auth.
        (M::GET, "/metrics".into(), None, AnyToken, StatusCode::OK),
        (
            M::GET,
            "/api/openapi.json".into(),
            None,
            Everyone,
            StatusCode::OK,
        ),
    ];
    for (method, path, body, allowed, ok) in routes {
        for who in [Who::Nobody, Who::Reader, Who::Worker, Who::Admin] {
            let token = match who {
                Who::Nobody => None,
                Who::Reader => Some(reader.as_str()),
                Who::Worker => Some(worker.as_str()),
                Who::Admin => Some(ADMIN),
            };
            let expected = match (allowed, who) {
                (Everyone, _) => ok,
                (_, Who::Nobody) => StatusCode::UNAUTHORIZED,
                (AnyToken, _) => ok,
                (Only(role), w) if role == w => ok,
                (Only(_), _) => StatusCode::FORBIDDEN,
            };
            let r = app.send(method.clone(), &path, token, body.clone()).await;
            assert_eq!(
                r.status, expected,
                "{method} {path} as {who:?}: {:?}",
                r.body
            );
            if !expected.is_success() {
                assert!(
                    r.body["error"]["code"].is_string(),
                    "{method} {path}: {:?}",
                    r.body
                );
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_and_revoked_tokens_are_refused() {
    let app = spawn_app().await;
    let r = app
        .client
        .get(app.url("/api/v1/chains"))
        .header("authorization", "Basic dXNlcjpwYXNz")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let r = app.get("/api/v1/chains", "icod_not-a-real-token").await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    assert_eq!(r.body["error"]["code"], "unauthorized");

    let created = app
        .post(
            "/api/v1/tokens",
            ADMIN,
            json!({"name": "temp", "role": "reader"}),
        )
        .await;
    let (id, secret) = (
        created.body["id"].as_str().unwrap().to_string(),
        created.body["token"].as_str().unwrap().to_string(),
    );
    assert_eq!(created.body["role"], "reader");
    assert_eq!(
        app.get("/api/v1/chains", &secret).await.status,
        StatusCode::OK
    );
    let listed = app.get("/api/v1/tokens", ADMIN).await.body;
    let entry = listed
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["id"] == id.as_str())
        .unwrap();
    assert!(
        entry.get("token").is_none() && entry.get("hash").is_none(),
        "{entry}"
    );
    // Only the hash is stored.
    let stored = app
        .scalar(&format!("SELECT hash FROM tokens WHERE id = '{id}'"))
        .await;
    assert_eq!(stored, sha256_hex(secret.as_bytes()).as_str());
    let r = app
        .send(
            Method::DELETE,
            &format!("/api/v1/tokens/{id}"),
            Some(ADMIN),
            None,
        )
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.body["revoked_at"].is_number());
    assert_eq!(
        app.get("/api/v1/chains", &secret).await.status,
        StatusCode::UNAUTHORIZED
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_first_start_creates_one_admin_token_and_later_starts_do_not() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    // A worker token made before the first start (as `icod token create` does) does not count.
    let url = test_database_url(dir.path());
    create_test_database(&url).await;
    let store = icod_server::store::Store::open(&url).await.unwrap();
    store
        .create_token("early worker", icod_server::store::tokens::Role::Worker)
        .await
        .unwrap();
    store.pool.close().await;
    let app = spawn_app_with(dir.clone(), |c| c.admin_token = None).await;
    let token = app
        .bootstrap_token
        .clone()
        .expect("first start prints a token");
    let r = app
        .post(
            "/api/v1/tokens",
            &token,
            json!({"name": "w", "role": "worker"}),
        )
        .await;
    assert_eq!(r.status, StatusCode::CREATED);
    app.stop().await.unwrap();
    let app = spawn_app_with(dir, |c| c.admin_token = None).await;
    assert!(app.bootstrap_token.is_none(), "shown once only");
    assert_eq!(
        app.get("/api/v1/tokens", &token).await.status,
        StatusCode::OK
    );
    assert_eq!(app.counts().await["tokens"], 3);
}

/// RFC 7235: the auth scheme is case-insensitive, so `bearer X` and `BEARER X` are `Bearer X`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bearer_scheme_is_case_insensitive() {
    let app = spawn_app().await;
    let reader = app.token("reader").await;
    for scheme in ["Bearer", "bearer", "BEARER", "bEaReR"] {
        let r = app
            .client
            .get(app.url("/api/v1/tokens"))
            .header("authorization", format!("{scheme} {ADMIN}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{scheme}");
        // The role is the token's whatever the spelling: a reader is still not an admin.
        let r = app
            .client
            .get(app.url("/api/v1/tokens"))
            .header("authorization", format!("{scheme} {reader}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::FORBIDDEN, "{scheme}");
    }
}

/// On an open dashboard only a request with no credentials at all reads anonymously: one that
/// carries a broken `Authorization` header (or token cookie) meant to authenticate and did not,
/// and gets 401 rather than being served as somebody else.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_open_dashboard_refuses_malformed_credentials_instead_of_reading_anonymously() {
    let app = spawn_app_with(Arc::new(tempfile::tempdir().unwrap()), |c| {
        c.open_dashboard = true
    })
    .await;
    let get = |auth: Option<reqwest::header::HeaderValue>, cookie: Option<&'static str>| {
        let mut req = app.client.get(app.url("/api/v1/chains"));
        if let Some(a) = auth {
            req = req.header("authorization", a);
        }
        if let Some(c) = cookie {
            req = req.header("cookie", c);
        }
        req.send()
    };
    use reqwest::header::HeaderValue;
    // No credentials: the anonymous reader.
    assert_eq!(get(None, None).await.unwrap().status(), StatusCode::OK);
    assert_eq!(
        get(None, Some("theme=dark")).await.unwrap().status(),
        StatusCode::OK,
        "another site's cookie is not a credential"
    );
    let malformed = [
        HeaderValue::from_static("Basic dXNlcjpwYXNz"),
        HeaderValue::from_static("Bearer"),
        HeaderValue::from_static("Bearer    "),
        HeaderValue::from_static("Token abc"),
        HeaderValue::from_static("BearerX abc"),
        HeaderValue::from_static(""),
        HeaderValue::from_bytes(b"Bearer \xff\xfe").unwrap(),
    ];
    for value in malformed {
        let r = get(Some(value.clone()), None).await.unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED, "{value:?}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["error"]["code"], "unauthorized", "{value:?}");
    }
    let r = get(None, Some("icod_token=%zz")).await.unwrap();
    assert_eq!(
        r.status(),
        StatusCode::UNAUTHORIZED,
        "an undecodable token cookie"
    );
    // A good token still authenticates as itself.
    let r = get(
        Some(HeaderValue::from_static("bearer test-admin-secret")),
        None,
    )
    .await
    .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
}
