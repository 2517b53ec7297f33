//! A table of bad inputs: each gets its 4xx with a JSON error body, never a 5xx, and leaves the
//! database (and the blob store) as it was.

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use crate::helpers::*;

enum Body {
    None,
    Json(Value),
    /// Raw bytes with a content type (or none).
    Raw(Option<&'static str>, Vec<u8>),
}

struct Case {
    what: &'static str,
    method: Method,
    path: String,
    body: Body,
    status: u16,
    field: Option<&'static str>,
}

fn case(
    what: &'static str,
    method: Method,
    path: impl Into<String>,
    body: Body,
    status: u16,
    field: Option<&'static str>,
) -> Case {
    Case {
        what,
        method,
        path: path.into(),
        body,
        status,
        field,
    }
}

fn with(edit: impl FnOnce(&mut Value)) -> Body {
    let mut s = spec("bad", &["L", "B"]);
    edit(&mut s);
    Body::Json(s)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_gets_its_4xx_json_error_and_changes_nothing() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let chain = app.submit(spec("good", &["L", "B"])).await;
    let chain_id = chain["id"].as_str().unwrap().to_string();
    let w = app.register(&wt, "w").await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap().to_string();
    let stage = g["stage_id"].as_str().unwrap().to_string();
    let unknown = "0190a5a0-0000-7000-8000-000000000000";
    let weights = b"some weights".to_vec();
    let good_sha = sha256_hex(&weights);
    let ckpt = |q: &str| format!("/api/v1/leases/{lease}/checkpoints?{q}");
    let chains = "/api/v1/chains";
    use Method as M;

    let cases = vec![
        case(
            "malformed JSON",
            M::POST,
            chains,
            Body::Raw(Some("application/json"), b"{\"name\":".to_vec()),
            400,
            Some("body"),
        ),
        case(
            "not JSON at all",
            M::POST,
            chains,
            Body::Raw(Some("application/json"), b"chain = [L]".to_vec()),
            400,
            Some("body"),
        ),
        case(
            "no content type",
            M::POST,
            chains,
            Body::Raw(None, serde_json::to_vec(&spec("x", &["L"])).unwrap()),
            415,
            None,
        ),
        case(
            "text content type",
            M::POST,
            chains,
            Body::Raw(Some("text/plain"), b"{}".to_vec()),
            415,
            None,
        ),
        case(
            "a JSON array",
            M::POST,
            chains,
            Body::Json(json!([])),
            422,
            Some("body"),
        ),
        case(
            "name of the wrong type",
            M::POST,
            chains,
            with(|s| s["name"] = json!(5)),
            422,
            Some("body"),
        ),
        case(
            "iterations as a string",
            M::POST,
            chains,
            with(|s| s["s1"]["iterations"] = json!("ten")),
            422,
            Some("body"),
        ),
        case(
            "unknown top-level field",
            M::POST,
            chains,
            with(|s| s["bogus"] = json!(1)),
            422,
            Some("body"),
        ),
        case(
            "unknown nested field",
            M::POST,
            chains,
            with(|s| s["s1"]["bogus"] = json!(1)),
            422,
            Some("body"),
        ),
        case(
            "missing dataset",
            M::POST,
            chains,
            with(|s| {
                s.as_object_mut().unwrap().remove("dataset");
            }),
            422,
            Some("body"),
        ),
        case(
            "chain naming an undefined model",
            M::POST,
            chains,
            with(|s| s["chain"] = json!(["L", "Q"])),
            422,
            Some("chain[1]"),
        ),
        case(
            "empty chain",
            M::POST,
            chains,
            with(|s| s["chain"] = json!([])),
            422,
            Some("chain"),
        ),
        case(
            "model twice in the chain",
            M::POST,
            chains,
            with(|s| s["chain"] = json!(["L", "L"])),
            422,
            Some("chain[1]"),
        ),
        case(
            "empty name",
            M::POST,
            chains,
            with(|s| s["name"] = json!("  ")),
            422,
            Some("name"),
        ),
        case(
            "negative lr",
            M::POST,
            chains,
            with(|s| s["s1"]["lr"] = json!(-0.1)),
            422,
            Some("s1.lr"),
        ),
        case(
            "absurd lr",
            M::POST,
            chains,
            with(|s| s["s3"] = json!({"lr": 1000.0})),
            422,
            Some("s3.lr"),
        ),
        case(
            "absurd iterations",
            M::POST,
            chains,
            with(|s| s["s1"]["iterations"] = json!(100_000_000_000u64)),
            422,
            Some("s1.iterations"),
        ),
        case(
            "zero batch size",
            M::POST,
            chains,
            with(|s| s["s2"] = json!({"batch_size": 0})),
            422,
            Some("s2.batch_size"),
        ),
        case(
            "negative kd weight",
            M::POST,
            chains,
            with(|s| s["kd"] = json!({"beta": -1.0})),
            422,
            Some("kd.beta"),
        ),
        case(
            "unknown preset",
            M::POST,
            chains,
            with(|s| s["models"]["L"]["preset"] = json!("huge")),
            422,
            Some("models.L.preset"),
        ),
        case(
            "path traversal in a model name",
            M::POST,
            chains,
            with(|s| {
                s["models"]["../../etc"] = json!({"preset": "tiny-s"});
                s["chain"] = json!(["L", "../../etc"]);
            }),
            422,
            Some("models.../../etc"),
        ),
        case(
            "noise out of range",
            M::POST,
            chains,
            with(|s| s["dataset"]["synthetic"]["noise"] = json!(-0.5)),
            422,
            Some("dataset.synthetic.noise"),
        ),
        case(
            "oversized body",
            M::POST,
            chains,
            Body::Raw(Some("application/json"), {
                let mut s = spec("big", &["L"]);
                s["name"] = json!("x".repeat(2 << 20));
                serde_json::to_vec(&s).unwrap()
            }),
            413,
            None,
        ),
        case(
            "chain id that is not a uuid",
            M::GET,
            format!("{chains}/42"),
            Body::None,
            400,
            Some("path"),
        ),
        case(
            "unknown chain",
            M::GET,
            format!("{chains}/{unknown}"),
            Body::None,
            404,
            None,
        ),
        case(
            "cancel an unknown chain",
            M::POST,
            format!("{chains}/{unknown}/cancel"),
            Body::None,
            404,
            None,
        ),
        case(
            "retry with nothing failed",
            M::POST,
            format!("{chains}/{chain_id}/retry"),
            Body::None,
            409,
            None,
        ),
        case(
            "status filter that is no status",
            M::GET,
            format!("{chains}?status=bogus"),
            Body::None,
            422,
            Some("status"),
        ),
        case(
            "page size zero",
            M::GET,
            format!("{chains}?limit=0"),
            Body::None,
            422,
            Some("limit"),
        ),
        case(
            "cursor that is not an id",
            M::GET,
            format!("{chains}?cursor=zzz"),
            Body::None,
            400,
            Some("query"),
        ),
        case(
            "unknown query parameter",
            M::GET,
            format!("{chains}?colour=red"),
            Body::None,
            400,
            Some("query"),
        ),
        case(
            "token with an unknown role",
            M::POST,
            "/api/v1/tokens",
            Body::Json(json!({"name": "x", "role": "root"})),
            422,
            Some("body"),
        ),
        case(
            "token with an empty name",
            M::POST,
            "/api/v1/tokens",
            Body::Json(json!({"name": "", "role": "reader"})),
            422,
            Some("name"),
        ),
        case(
            "revoke an unknown token",
            M::DELETE,
            format!("/api/v1/tokens/{unknown}"),
            Body::None,
            404,
            None,
        ),
        case(
            "worker with an empty name",
            M::POST,
            "/api/v1/workers/register",
            Body::Json(json!({"name": ""})),
            422,
            Some("name"),
        ),
        case(
            "lease as another (unknown) worker",
            M::POST,
            format!("/api/v1/workers/{unknown}/lease?wait=0"),
            Body::None,
            403,
            None,
        ),
        case(
            "negative wait",
            M::POST,
            format!("/api/v1/workers/{w}/lease?wait=-1"),
            Body::None,
            400,
            Some("query"),
        ),
        case(
            "heartbeat on an unknown lease",
            M::POST,
            format!("/api/v1/leases/{unknown}/heartbeat"),
            Body::None,
            404,
            None,
        ),
        case(
            "metric value of the wrong type",
            M::POST,
            format!("/api/v1/leases/{lease}/metrics"),
            Body::Json(json!({"points": [{"iteration": 0, "key": "loss", "value": "low"}]})),
            422,
            Some("body"),
        ),
        case(
            "metric key with a space",
            M::POST,
            format!("/api/v1/leases/{lease}/metrics"),
            Body::Json(
                json!({"points": [{"iteration": 0, "key": "lo ss", "value": 1.0}, {"iteration": 1, "key": "ok", "value": 1.0}]}),
            ),
            422,
            Some("points[0].key"),
        ),
        case(
            "negative iteration",
            M::POST,
            format!("/api/v1/leases/{lease}/metrics"),
            Body::Json(
                json!({"points": [{"iteration": 1, "key": "ok", "value": 1.0}, {"iteration": -1, "key": "loss", "value": 1.0}]}),
            ),
            422,
            Some("points[1].iteration"),
        ),
        case(
            "unknown field in a point",
            M::POST,
            format!("/api/v1/leases/{lease}/metrics"),
            Body::Json(
                json!({"points": [{"iteration": 0, "key": "loss", "value": 1.0, "unit": "nats"}]}),
            ),
            422,
            Some("body"),
        ),
        case(
            "failure without a message",
            M::POST,
            format!("/api/v1/leases/{lease}/fail"),
            Body::Json(json!({"retryable": true})),
            422,
            Some("body"),
        ),
        case(
            "metrics for an unknown lease",
            M::POST,
            format!("/api/v1/leases/{unknown}/metrics"),
            Body::Json(json!({"points": []})),
            404,
            None,
        ),
        case(
            "wrong sha256",
            M::PUT,
            ckpt(&format!(
                "kind=best&model=L&sha256={}",
                sha256_hex(b"other bytes")
            )),
            Body::Raw(None, weights.clone()),
            422,
            Some("sha256"),
        ),
        case(
            "sha256 that is not hex",
            M::PUT,
            ckpt("kind=best&model=L&sha256=xyz"),
            Body::Raw(None, weights.clone()),
            422,
            Some("sha256"),
        ),
        case(
            "path traversal in a checkpoint's model",
            M::PUT,
            ckpt(&format!(
                "kind=best&model=..%2F..%2Fetc%2Fpasswd&sha256={good_sha}"
            )),
            Body::Raw(None, weights.clone()),
            422,
            Some("model"),
        ),
        case(
            "a model the stage does not train",
            M::PUT,
            ckpt(&format!("kind=best&model=B&sha256={good_sha}")),
            Body::Raw(None, weights.clone()),
            422,
            Some("model"),
        ),
        case(
            "unknown checkpoint kind",
            M::PUT,
            ckpt(&format!("kind=final&model=L&sha256={good_sha}")),
            Body::Raw(None, weights.clone()),
            400,
            Some("query"),
        ),
        case(
            "checkpoint larger than the limit",
            M::PUT,
            ckpt(&format!("kind=last&model=L&sha256={good_sha}")),
            Body::Raw(None, vec![0u8; (1 << 20) + 1]),
            413,
            None,
        ),
        case(
            "checkpoint for an unknown lease",
            M::PUT,
            format!("/api/v1/leases/{unknown}/checkpoints?kind=best&model=L&sha256={good_sha}"),
            Body::Raw(None, weights.clone()),
            404,
            None,
        ),
        case(
            "unknown checkpoint",
            M::GET,
            format!("/api/v1/checkpoints/{unknown}"),
            Body::None,
            404,
            None,
        ),
        case(
            "unknown checkpoint's blob",
            M::GET,
            format!("/api/v1/checkpoints/{unknown}/blob"),
            Body::None,
            404,
            None,
        ),
        case(
            "max_points of one",
            M::GET,
            format!("/api/v1/stages/{stage}/metrics?max_points=1"),
            Body::None,
            422,
            Some("max_points"),
        ),
        case(
            "max_points that is not a number",
            M::GET,
            format!("/api/v1/stages/{stage}/metrics?max_points=many"),
            Body::None,
            400,
            Some("query"),
        ),
        case(
            "metrics of an unknown stage",
            M::GET,
            format!("/api/v1/stages/{unknown}/metrics"),
            Body::None,
            404,
            None,
        ),
        case(
            "no such route",
            M::GET,
            "/api/v1/nothing-here",
            Body::None,
            404,
            None,
        ),
        case("wrong method", M::DELETE, chains, Body::None, 405, None),
    ];
    assert!(cases.len() >= 30, "{} cases", cases.len());

    let before = app.counts().await;
    for c in cases {
        // Worker routes with the worker token, the rest with the admin's.
        let token = if c.path.starts_with("/api/v1/leases") || c.path.starts_with("/api/v1/workers")
        {
            wt.as_str()
        } else {
            ADMIN
        };
        let mut req = app
            .client
            .request(c.method.clone(), app.url(&c.path))
            .bearer_auth(token);
        if let Some(key) = app.key_for(&c.path) {
            req = req.header("Icod-Worker-Key", key);
        }
        req = match c.body {
            Body::None => req,
            Body::Json(v) => req.json(&v),
            Body::Raw(ct, bytes) => {
                let req = req.body(bytes);
                match ct {
                    Some(ct) => req.header(reqwest::header::CONTENT_TYPE, ct),
                    None => req,
                }
            }
        };
        let r = reply(
            req.send()
                .await
                .unwrap_or_else(|e| panic!("{}: {e:?}", c.what)),
        )
        .await;
        assert_eq!(r.status.as_u16(), c.status, "{}: {:?}", c.what, r.body);
        assert!(r.status.is_client_error(), "{}", c.what);
        assert_eq!(
            r.content_type.as_deref(),
            Some("application/json"),
            "{}: JSON error body",
            c.what
        );
        let e = &r.body["error"];
        assert!(e["code"].is_string(), "{}: {:?}", c.what, r.body);
        assert!(
            !e["message"].as_str().unwrap_or("").is_empty(),
            "{}: {:?}",
            c.what,
            r.body
        );
        if let Some(field) = c.field {
            assert_eq!(e["field"], field, "{}: {:?}", c.what, r.body);
        }
    }
    assert_eq!(app.counts().await, before, "the database is unchanged");
    assert!(app.files_under("blobs").is_empty(), "no blob stored");
    assert!(app.files_under("tmp").is_empty(), "no temp file left");
    // The lease is still current: nothing above disturbed it.
    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/heartbeat"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
}
