//! The dashboard in a real headless Chromium (Debian's `chromium`, driven through its
//! `chromedriver`), against the real `icod server` with a chain running on a real `icod
//! worker`. Screenshots of each page go to `target/tmp/dashboard-screenshots/`.
//!
//! `.ci/run` installs Chromium and ChromeDriver; elsewhere: `apt-get install chromium
//! chromium-driver`.

mod common;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};

const ADMIN: &str = "dashboard-browser-test-admin";
const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// chromedriver on a free port, and a WebDriver session of headless Chromium through it.
struct Browser {
    _driver: Proc,
    _profile: tempfile::TempDir,
    client: Client,
}

async fn browser() -> Browser {
    for bin in [CHROMIUM, CHROMEDRIVER] {
        assert!(
            Path::new(bin).exists(),
            "{bin} is missing: the browser tests need Debian's chromium and chromium-driver \
             (`apt-get install chromium chromium-driver`; .ci/run installs them)"
        );
    }
    let port = free_port();
    let driver = Proc(
        Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts"),
    );
    let profile = tempfile::tempdir().unwrap();
    // N.B. the background-networking flags keep Chromium from calling out of this closed
    // network at every start; --no-sandbox because CI runs as root.
    let caps = json!({
        "goog:chromeOptions": {
            "binary": CHROMIUM,
            "args": [
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", "--window-size=1400,1100",
                format!("--user-data-dir={}", profile.path().display()),
            ],
        },
    });
    let caps = caps.as_object().unwrap().clone();
    let url = format!("http://127.0.0.1:{port}");
    let deadline = Instant::now() + Duration::from_secs(30);
    let client = loop {
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        match ClientBuilder::new(connector)
            .capabilities(caps.clone())
            .connect(&url)
            .await
        {
            Ok(c) => break c,
            Err(e) if Instant::now() < deadline => {
                eprintln!("waiting for chromedriver: {e}");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("no WebDriver session: {e}"),
        }
    };
    Browser {
        _driver: driver,
        _profile: profile,
        client,
    }
}

fn screenshot_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard-screenshots");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

async fn screenshot(c: &Client, name: &str) {
    let png = c.screenshot().await.expect("a screenshot");
    assert!(png.starts_with(b"\x89PNG"), "{name}: not a PNG");
    std::fs::write(screenshot_dir().join(format!("{name}.png")), png).unwrap();
}

/// Runs `script` (a JS expression's body, `return …`) until it returns true.
async fn wait_js(c: &Client, what: &str, within: Duration, script: &str) {
    let deadline = Instant::now() + within;
    loop {
        let v = c.execute(script, vec![]).await.unwrap_or(Value::Null);
        if v == Value::Bool(true) {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: not within {within:?} (last {v})\n{}",
            c.source().await.unwrap_or_default()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn js(c: &Client, script: &str) -> Value {
    c.execute(script, vec![]).await.expect(script)
}

/// The stage boxes as (plan id, status).
async fn boxes(c: &Client) -> Vec<(String, String)> {
    let v = js(
        c,
        "return [...document.querySelectorAll('.stage')].map(b => [b.dataset.stage, b.dataset.status]);",
    )
    .await;
    serde_json::from_value(v).unwrap()
}

/// The text and `data-status` of the element matching `css`, once it exists, read in one
/// script: live parts of a page are replaced as events arrive, so an element handle held
/// across two WebDriver calls can go stale.
async fn read_live(c: &Client, css: &str) -> (String, String) {
    let sel = serde_json::to_string(css).unwrap();
    wait_js(
        c,
        css,
        Duration::from_secs(30),
        &format!("return document.querySelector({sel}) !== null;"),
    )
    .await;
    let v = js(
        c,
        &format!(
            "const e = document.querySelector({sel}); return [e.innerText, e.dataset.status || ''];"
        ),
    )
    .await;
    serde_json::from_value(v).unwrap()
}

/// Clicks the element matching `css` like a user, trying again when a live refresh replaced
/// it between finding and clicking.
async fn click_live(c: &Client, css: &str) {
    for attempt in 0.. {
        let clicked = match c.find(Locator::Css(css)).await {
            Ok(e) => e.click().await,
            Err(e) => Err(e),
        };
        match clicked {
            Ok(()) => return,
            Err(e) if attempt < 20 => {
                eprintln!("clicking {css}: {e}; again");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => panic!("clicking {css}: {e}"),
        }
    }
}

fn http() -> reqwest::Client {
    reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap()
}

/// `GET url` as JSON, with the admin token when `admin`.
async fn get_json(url: &str, admin: bool) -> Value {
    let mut req = http().get(url);
    if admin {
        req = req.bearer_auth(ADMIN);
    }
    req.send().await.unwrap().json().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_chain_page_follows_a_running_chain_and_cancels_it() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server_on("127.0.0.1:0", &data, ADMIN, &["--lease-seconds", "6"]);
    let token = worker_token(&data);
    let reader = ok(
        icod()
            .args(["token", "create", "--role", "reader", "--name", "r"])
            .arg("--data-dir")
            .arg(&data)
            .output()
            .unwrap(),
        "icod token create",
    )
    .trim()
    .to_string();
    let spec = tmp.path().join("long.toml");
    std::fs::write(&spec, long_tiny(400)).unwrap();
    let (_worker, log) = start_worker(&url, &token, "w1", tmp.path());
    let id = submit(&spec, &url, ADMIN);

    // Without a token: refused, the page and the API alike.
    let web = http();
    let r = web.get(format!("{url}/")).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert!(r.text().await.unwrap().contains("id=\"login\""));
    let r = web
        .get(format!("{url}/api/v1/chains/{id}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    // A reader may look but not act.
    let r = web
        .post(format!("{url}/chains/{id}/cancel"))
        .header("cookie", format!("icod_token={reader}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    assert!(r.text().await.unwrap().contains("admin token"));

    let b = browser().await;
    let c = &b.client;
    c.goto(&format!("{url}/chains/{id}")).await.unwrap();
    c.wait().for_element(Locator::Css("#login")).await.unwrap();
    let (asked, _) = read_live(c, "#login-message").await;
    assert!(asked.contains("needs a token"), "{asked}");
    screenshot(c, "login").await;
    let field = c.find(Locator::Css("input[name=token]")).await.unwrap();
    field.send_keys("not-a-token").await.unwrap();
    c.find(Locator::Css("#login button"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    // N.B. the first login page has a message too ("needs a token"): wait for the new one.
    wait_js(
        c,
        "the wrong token refused",
        Duration::from_secs(10),
        "return (document.getElementById('login-message')?.innerText || '').includes('not a valid token');",
    )
    .await;
    let field = c.find(Locator::Css("input[name=token]")).await.unwrap();
    field.send_keys(ADMIN).await.unwrap();
    c.find(Locator::Css("#login button"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    // Logged in, back at the page asked for.
    c.wait().for_element(Locator::Css("#boxes")).await.unwrap();
    assert!(c.current_url().await.unwrap().path().ends_with(&id));

    wait_js(
        c,
        "S1 shown running",
        Duration::from_secs(60),
        "return document.querySelector('.stage[data-stage=\"s1:L\"]')?.dataset.status === 'running';",
    )
    .await;
    let shown = boxes(c).await;
    assert_eq!(
        shown,
        [
            ("s1:L".to_string(), "running".to_string()),
            ("s2:L>S".to_string(), "queued".to_string()),
            ("s3:L<>S".to_string(), "queued".to_string()),
        ]
    );
    // The learning curve gains points without a reload: a marker set on this page survives.
    js(c, "window.__same_page = 42; return true;").await;
    wait_js(
        c,
        "the loss curve has points",
        Duration::from_secs(30),
        "return Number(document.getElementById('chart-loss').dataset.points) > 0;",
    )
    .await;
    let first: u64 = js(
        c,
        "return Number(document.getElementById('chart-loss').dataset.points);",
    )
    .await
    .as_u64()
    .unwrap();
    wait_js(
        c,
        "the loss curve gains points",
        Duration::from_secs(30),
        &format!("return Number(document.getElementById('chart-loss').dataset.points) > {first};"),
    )
    .await;
    assert_eq!(
        js(c, "return window.__same_page;").await,
        json!(42),
        "reloaded"
    );
    // The box's iteration moved on too, from the same live stream.
    wait_js(
        c,
        "S1's box shows progress",
        Duration::from_secs(30),
        "return Number(document.querySelector('.stage[data-stage=\"s1:L\"] .iter').dataset.iteration) > 0;",
    )
    .await;
    assert!(
        js(
            c,
            "return document.querySelector('#chart-loss canvas') !== null;"
        )
        .await
        .as_bool()
        .unwrap(),
        "uPlot drew a canvas"
    );
    screenshot(c, "chain-running").await;

    c.goto(&format!("{url}/")).await.unwrap();
    let (text, status) = read_live(c, &format!("tr[data-chain-id=\"{id}\"]")).await;
    assert_eq!(status, "running");
    assert!(text.contains("s1:L on w1"), "{text}");
    assert!(text.contains("0/3"), "{text}");
    screenshot(c, "chains").await;

    c.goto(&format!("{url}/workers")).await.unwrap();
    let (text, status) = read_live(c, "tr[data-worker=\"w1\"]").await;
    assert_eq!(status, "busy");
    assert!(text.contains("s1:L"), "{text}");
    screenshot(c, "workers").await;

    // Cancel from the page: the worker stops within a heartbeat.
    c.goto(&format!("{url}/chains/{id}")).await.unwrap();
    c.wait().for_element(Locator::Css("#cancel")).await.unwrap();
    js(c, "window.confirm = () => true; return true;").await;
    click_live(c, "#cancel").await;
    wait_js(
        c,
        "the chain shown canceled",
        Duration::from_secs(10),
        "return document.getElementById('chain-status')?.dataset.status === 'canceled';",
    )
    .await;
    assert!(boxes(c).await.iter().all(|(_, s)| s == "canceled"));
    wait_for_log(
        &log,
        "stage stopped: the lease has ended",
        Duration::from_secs(4),
    );
    let api = get_json(&format!("{url}/api/v1/chains/{id}"), true).await;
    assert_eq!(api["status"], "canceled");
    screenshot(c, "chain-canceled").await;
    b.client.close().await.unwrap();
}

/// As the page formats it: a fraction in percent with one decimal.
fn pct(v: &Value) -> String {
    v.as_f64()
        .map_or("–".to_string(), |v| format!("{:.1}", v * 100.0))
}

fn fixed(v: &Value, digits: usize) -> String {
    v.as_f64()
        .map_or("–".to_string(), |v| format!("{v:.digits$}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_chain_shows_the_models_table_of_the_api() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server_on(
        "127.0.0.1:0",
        &data,
        ADMIN,
        &["--lease-seconds", "6", "--open-dashboard"],
    );
    let token = worker_token(&data);
    let spec = tmp.path().join("tiny.toml");
    std::fs::write(&spec, TINY).unwrap();
    let (_worker, log) = start_worker(&url, &token, "w1", tmp.path());
    let id = submit(&spec, &url, ADMIN);
    wait_for_chain(&url, ADMIN, &id, 3, Duration::from_secs(180), &[&log]);

    // Open dashboard: no login, and no actions for an anonymous reader.
    let b = browser().await;
    let c = &b.client;
    c.goto(&format!("{url}/chains/{id}")).await.unwrap();
    c.wait().for_element(Locator::Css("#models")).await.unwrap();
    assert!(c.find(Locator::Css("#cancel")).await.is_err());
    let api = get_json(&format!("{url}/api/v1/chains/{id}"), false).await;
    assert_eq!(api["status"], "succeeded");
    let models = api["report"]["models"].as_array().unwrap();
    assert_eq!(models.len(), 2, "{api}");
    let shown: Value = js(
        c,
        "const rows = {};
         for (const tr of document.querySelectorAll('#models tbody tr')) {
           const row = {};
           for (const td of tr.querySelectorAll('td')) row[td.dataset.field] = td.textContent.trim();
           rows[tr.dataset.model] = row;
         }
         return rows;",
    )
    .await;
    for m in models {
        let name = m["model"].as_str().unwrap();
        let row = &shown[name];
        let u = &m["val_unseen"];
        assert!(u["sr"].is_number(), "{name} has val_unseen scores: {m}");
        let expected = [
            ("stage", m["stage"].as_str().unwrap().to_string()),
            ("hidden", m["hidden"].to_string()),
            ("params_m", fixed(&m["params_m"], 2)),
            ("gflops", fixed(&m["gflops"], 2)),
            ("fps", fixed(&m["fps"], 1)),
            ("sr", pct(&u["sr"])),
            ("spl", pct(&u["spl"])),
            ("ne", fixed(&u["ne"], 2)),
            ("osr", pct(&u["osr"])),
            ("ndtw", pct(&u["ndtw"])),
            ("sdtw", pct(&u["sdtw"])),
        ];
        for (field, want) in expected {
            assert_eq!(row[field], json!(want), "{name}.{field}: {row} vs {m}");
        }
        assert!(m["fps"].as_f64().unwrap() > 0.0, "the worker timed {name}");
    }
    // The S3 table and the checkpoints, with download links that serve the bytes.
    let s3 = js(
        c,
        "return document.querySelectorAll('#s3 tbody tr').length;",
    )
    .await;
    assert_eq!(s3, json!(2));
    let link = js(
        c,
        "return document.querySelector('#checkpoints a[download]').getAttribute('href');",
    )
    .await;
    let blob = http()
        .get(format!("{url}{}", link.as_str().unwrap()))
        .send()
        .await
        .unwrap();
    assert_eq!(blob.status(), 200);
    assert!(blob.headers().contains_key("x-icod-sha256"));
    // Clicking another stage shows its curves without leaving the page.
    js(c, "window.__same_page = 7; return true;").await;
    click_live(c, ".stage[data-stage=\"s1:L\"]").await;
    wait_js(
        c,
        "S1's validation curve",
        Duration::from_secs(10),
        "return (document.getElementById('chart-validation').dataset.series || '').split(',').includes('val_unseen/sr');",
    )
    .await;
    assert_eq!(js(c, "return window.__same_page;").await, json!(7));
    // Only S1's series: S1 names its points without a model.
    let series = js(
        c,
        "return document.getElementById('chart-loss').dataset.series;",
    )
    .await;
    assert!(
        series
            .as_str()
            .unwrap()
            .split(',')
            .all(|k| !k.contains('/') || k.starts_with("loss/")),
        "{series}"
    );
    screenshot(c, "chain-finished").await;
    b.client.close().await.unwrap();
}

#[test]
fn an_open_dashboard_is_refused_off_loopback() {
    let tmp = tempfile::tempdir().unwrap();
    let out = icod()
        .args(["server", "--bind", "0.0.0.0:0", "--open-dashboard"])
        .arg("--data-dir")
        .arg(tmp.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--open-dashboard") && err.contains("loopback"),
        "{err}"
    );
}
