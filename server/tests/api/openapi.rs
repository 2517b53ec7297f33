//! `GET /api/openapi.json` documents exactly the routes the router serves.

use std::collections::BTreeSet;

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use crate::helpers::*;

const METHODS: [&str; 5] = ["get", "post", "put", "delete", "patch"];

/// Every route of issue 5, as (method, path template). The router and the document are built
/// from one table (`routes::api`), so this list checks that table, and the probes below check
/// that the live router serves what the document says.
const ROUTES: &[(&str, &str)] = &[
    ("get", "/healthz"),
    ("get", "/metrics"),
    ("get", "/api/openapi.json"),
    ("get", "/api/v1/events"),
    ("get", "/api/v1/tokens"),
    ("post", "/api/v1/tokens"),
    ("delete", "/api/v1/tokens/{id}"),
    ("get", "/api/v1/chains"),
    ("post", "/api/v1/chains"),
    ("get", "/api/v1/chains/{id}"),
    ("post", "/api/v1/chains/{id}/cancel"),
    ("post", "/api/v1/chains/{id}/pause"),
    ("post", "/api/v1/chains/{id}/resume"),
    ("post", "/api/v1/chains/{id}/retry"),
    ("get", "/api/v1/workers"),
    ("post", "/api/v1/workers/register"),
    ("post", "/api/v1/workers/{id}/lease"),
    ("post", "/api/v1/leases/{id}/heartbeat"),
    ("post", "/api/v1/leases/{id}/metrics"),
    ("post", "/api/v1/leases/{id}/complete"),
    ("post", "/api/v1/leases/{id}/fail"),
    ("put", "/api/v1/leases/{id}/checkpoints"),
    ("put", "/api/v1/leases/{id}/candidates"),
    ("get", "/api/v1/evaluations/{id}/checkpoint"),
    ("post", "/api/v1/evaluations/{id}/heartbeat"),
    ("post", "/api/v1/evaluations/{id}/result"),
    ("post", "/api/v1/evaluations/{id}/fail"),
    ("get", "/api/v1/checkpoints/{id}"),
    ("get", "/api/v1/checkpoints/{id}/blob"),
    ("post", "/api/v1/weights"),
    ("get", "/api/v1/weights/{id}"),
    ("get", "/api/v1/weights/{id}/blob"),
    ("get", "/api/v1/stages/{id}/checkpoints"),
    ("get", "/api/v1/stages/{id}/leases"),
    ("get", "/api/v1/stages/{id}/metrics"),
];

fn is_no_route(r: &Reply) -> bool {
    r.status == StatusCode::NOT_FOUND
        && r.body["error"]["message"]
            .as_str()
            .is_some_and(|m| m.starts_with("no route"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openapi_document_lists_exactly_the_routes_the_router_serves() {
    let app = spawn_app().await;
    let r = app.send(Method::GET, "/api/openapi.json", None, None).await;
    assert_eq!(r.status, StatusCode::OK, "public, like /healthz");
    let doc = r.body;
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."), "{doc}");
    assert_eq!(doc["info"]["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(
        doc,
        serde_json::to_value(icod_server::openapi_document()).unwrap(),
        "the served document is the library's"
    );

    let mut documented = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            assert!(METHODS.contains(&method.as_str()), "{method} {path}");
            documented.insert((method.clone(), path.clone()));
            let public = path == "/healthz" || path == "/api/openapi.json";
            let security = &op["security"];
            if public {
                assert_eq!(security, &json!([{}]), "{path} needs no token");
            } else {
                assert!(
                    security.is_null(),
                    "{method} {path} takes the global bearer"
                );
            }
            assert!(
                op["responses"].as_object().is_some_and(|r| !r.is_empty()),
                "{method} {path}"
            );
        }
    }
    let expected: BTreeSet<(String, String)> = ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(documented, expected);
    assert_eq!(doc["security"], json!([{"bearer": []}]));
    assert_eq!(
        doc["components"]["securitySchemes"]["bearer"]["scheme"],
        "bearer"
    );
    for schema in [
        "ChainDetail",
        "Stage",
        "Grant",
        "Checkpoint",
        "ErrorBody",
        "Event",
    ] {
        assert!(
            doc["components"]["schemas"][schema].is_object(),
            "schema {schema}"
        );
    }

    // Every reference resolves.
    fn refs<'a>(v: &'a Value, out: &mut Vec<&'a str>) {
        match v {
            Value::Object(m) => {
                if let Some(Value::String(r)) = m.get("$ref") {
                    out.push(r);
                }
                m.values().for_each(|v| refs(v, out));
            }
            Value::Array(a) => a.iter().for_each(|v| refs(v, out)),
            _ => {}
        }
    }
    let mut all = vec![];
    refs(&doc, &mut all);
    assert!(all.len() > 20);
    for r in all {
        let name = r.strip_prefix("#/components/schemas/").expect(r);
        assert!(
            doc["components"]["schemas"][name].is_object(),
            "dangling {r}"
        );
    }
    let upload = &doc["paths"]["/api/v1/leases/{id}/checkpoints"]["put"]["requestBody"]["content"]
        ["application/octet-stream"]["schema"];
    assert_eq!(upload["$ref"], "#/components/schemas/Bytes");
    let bytes = &doc["components"]["schemas"]["Bytes"];
    assert_eq!(
        (&bytes["type"], &bytes["format"]),
        (&json!("string"), &json!("binary")),
        "raw bytes, not an array of integers"
    );

    // The live router: every documented (method, path) is served (without a token: 401, or
    // the answer of a public route), and no other method is served on a documented path.
    let unknown = "0190a5a0-0000-7000-8000-000000000000";
    let paths: BTreeSet<&String> = documented.iter().map(|(_, p)| p).collect();
    for path in paths {
        let concrete = path.replace("{id}", unknown);
        for method in METHODS {
            let r = app
                .send(
                    Method::from_bytes(method.to_uppercase().as_bytes()).unwrap(),
                    &concrete,
                    None,
                    None,
                )
                .await;
            if documented.contains(&(method.to_string(), path.clone())) {
                assert!(
                    !is_no_route(&r) && r.status != StatusCode::METHOD_NOT_ALLOWED,
                    "{method} {path} is documented but not served: {} {:?}",
                    r.status,
                    r.body
                );
                let public = path == "/healthz" || path == "/api/openapi.json";
                let want = if public {
                    StatusCode::OK
                } else {
                    StatusCode::UNAUTHORIZED
                };
                assert_eq!(r.status, want, "{method} {path}");
            } else {
                assert_eq!(
                    r.status,
                    StatusCode::METHOD_NOT_ALLOWED,
                    "{method} {path} is served but not documented"
                );
            }
        }
    }
    let r = app.send(Method::GET, "/api/v2/chains", None, None).await;
    assert!(is_no_route(&r), "{:?}", r.body);
}

/// The document says what the handlers check, so a client generated from it never sends what
/// gets a 4xx for its shape. Each limit is read from the document, and the live server is
/// probed on both sides of a few of them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_document_states_the_limits_the_server_enforces() {
    let app = spawn_app().await;
    let doc = app
        .send(Method::GET, "/api/openapi.json", None, None)
        .await
        .body;
    let param = |method: &str, path: &str, name: &str| -> Value {
        doc["paths"][path][method]["parameters"]
            .as_array()
            .unwrap_or_else(|| panic!("{method} {path} has parameters"))
            .iter()
            .find(|p| p["name"] == name)
            .unwrap_or_else(|| panic!("{method} {path} ?{name}"))["schema"]
            .clone()
    };
    let schema = |name: &str| doc["components"]["schemas"][name].clone();

    let max_points = param("get", "/api/v1/stages/{id}/metrics", "max_points");
    assert_eq!(
        (&max_points["minimum"], &max_points["maximum"]),
        (&json!(2), &json!(100_000))
    );
    let limit = param("get", "/api/v1/chains", "limit");
    assert_eq!(
        (&limit["minimum"], &limit["maximum"]),
        (&json!(1), &json!(200))
    );
    let status = param("get", "/api/v1/chains", "status");
    let statuses: BTreeSet<&str> = status["enum"]
        .as_array()
        .unwrap_or_else(|| panic!("{status}"))
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(
        statuses,
        icod_api::status::ChainStatus::names().into_iter().collect(),
        "{status}"
    );
    let sha = param("put", "/api/v1/leases/{id}/checkpoints", "sha256");
    assert_eq!(sha["pattern"], "^[0-9a-f]{64}$");
    let model = param("put", "/api/v1/leases/{id}/checkpoints", "model");
    assert_eq!(model["pattern"], "^[A-Za-z0-9_-]{1,32}$");

    let point = schema("Point");
    assert_eq!(point["properties"]["iteration"]["minimum"], 0, "{point}");
    let key = &point["properties"]["key"];
    assert_eq!(key["pattern"], "^[A-Za-z0-9_./:-]{1,128}$", "{key}");
    assert_eq!(
        (&key["minLength"], &key["maxLength"]),
        (&json!(1), &json!(128))
    );
    assert_eq!(
        schema("MetricsBatch")["properties"]["points"]["maxItems"],
        10_000
    );
    assert_eq!(
        schema("Failure")["properties"]["message"]["maxLength"],
        1024
    );
    let worker = schema("WorkerInfo");
    let cores = &worker["properties"]["cores"];
    assert_eq!(
        (&cores["minimum"], &cores["maximum"]),
        (&json!(1), &json!(65_536))
    );
    let memory = &worker["properties"]["memory_mib"];
    assert_eq!(
        (&memory["minimum"], &memory["maximum"]),
        (&json!(1), &json!(1u64 << 40))
    );
    for (s, field) in [
        ("WorkerInfo", "name"),
        ("WorkerInfo", "host"),
        ("WorkerInfo", "version"),
        ("CreateToken", "name"),
    ] {
        let f = &schema(s)["properties"][field];
        assert_eq!(
            (&f["minLength"], &f["maxLength"], &f["pattern"]),
            (&json!(1), &json!(128), &json!("\\S")),
            "{s}.{field}: {f}"
        );
    }

    // The server agrees at the edges.
    let reader = app.token("reader").await;
    let chain = app.submit(spec("edges", &["L"])).await;
    let stage = chain["stages"][0]["id"].as_str().unwrap();
    for (q, ok) in [(2, true), (100_000, true), (1, false), (100_001, false)] {
        let r = app
            .get(
                &format!("/api/v1/stages/{stage}/metrics?max_points={q}"),
                &reader,
            )
            .await;
        assert_eq!(r.status.is_success(), ok, "max_points={q}: {:?}", r.body);
    }
    for (q, ok) in [(1, true), (200, true), (0, false), (201, false)] {
        let r = app.get(&format!("/api/v1/chains?limit={q}"), &reader).await;
        assert_eq!(r.status.is_success(), ok, "limit={q}: {:?}", r.body);
    }
    for s in &statuses {
        let r = app
            .get(&format!("/api/v1/chains?status={s}"), &reader)
            .await;
        assert_eq!(r.status, StatusCode::OK, "status={s}: {:?}", r.body);
    }
    let wt = app.token("worker").await;
    for (name, ok) in [
        ("x".repeat(128), true),
        ("é".repeat(128), true),
        ("x".repeat(129), false),
        (" ".into(), false),
    ] {
        let r = app
            .post(
                "/api/v1/workers/register",
                &wt,
                json!({"name": name, "cores": 65_536, "memory_mib": 1u64 << 40}),
            )
            .await;
        assert_eq!(r.status.is_success(), ok, "{name:?}: {:?}", r.body);
        let r = app
            .post(
                "/api/v1/tokens",
                ADMIN,
                json!({"name": name, "role": "reader"}),
            )
            .await;
        assert_eq!(r.status.is_success(), ok, "{name:?}: {:?}", r.body);
    }
    // The longest documented failure message, in 4-byte characters, is within the byte limit.
    let w = app.register(&wt, "w").await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap();
    let r = app
        .post(
            &format!("/api/v1/leases/{lease}/fail"),
            &wt,
            json!({"retryable": false, "message": "🦀".repeat(1024)}),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
}
