//! The dashboard's pages. Each reads what it shows from the store and renders one template;
//! `?fragment=NAME` renders just that block of it, which the page's script fetches to redraw
//! a part when an event says it changed.

use std::collections::HashMap;

use axum::extract::{Path, Query, State};
use axum::http::header::LOCATION;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use icod_api::checkpoint::CheckpointKind;
use minijinja::{context, Value};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::session::{AdminViewer, Viewer};
use super::templates;
use super::view::{duration, page_error, render};
use crate::state::AppState;
use crate::store::chains::ChainDetail;
use crate::store::checkpoints::Checkpoint;
use crate::store::dashboard::StageProgress;
use crate::store::report::chain_models;
use crate::store::{ms, StoreError};
use icod_api::compare::{tables, StudentResult, Table};
use icod_api::spec::StageKind;
use icod_api::status::{ChainStatus, EvaluationStatus, StageStatus};
use icod_api::views::ChainWithReport;
use icod_api::views::StageEvaluation;

/// Chains per page of the list.
const PER_PAGE: u32 = 50;

fn store_error(e: StoreError) -> Response {
    if e.status().is_server_error() {
        tracing::error!(error = %e, "dashboard page");
    }
    page_error(e.status(), &e.to_string())
}

/// Renders the whole template, or only the block named by `fragment`.
fn render_page(name: &str, fragment: Option<&str>, ctx: Value) -> Response {
    let Some(block) = fragment else {
        return render(StatusCode::OK, name, ctx);
    };
    let rendered = templates().get_template(name).and_then(|t| {
        t.render_captured(ctx)?
            .with_state_mut(|state| state.render_block(block))
    });
    match rendered {
        Ok(html) => axum::response::Html(html).into_response(),
        Err(e) => page_error(
            StatusCode::NOT_FOUND,
            &format!("fragment: {block:?} is not a part of this page ({e})"),
        ),
    }
}

fn viewer_ctx(v: &Viewer) -> Value {
    context! { admin => v.is_admin(), logged_in => v.logged_in(), role => v.0.role.as_str() }
}

#[derive(Deserialize)]
pub struct ChainsQuery {
    status: Option<String>,
    page: Option<u32>,
    fragment: Option<String>,
}

pub async fn chains(
    State(state): State<AppState>,
    viewer: Viewer,
    Query(q): Query<ChainsQuery>,
) -> Response {
    let status = q.status.filter(|s| !s.is_empty() && s != "all");
    if let Some(s) = &status {
        if s.parse::<ChainStatus>().is_err() {
            return page_error(
                StatusCode::UNPROCESSABLE_ENTITY,
                &format!(
                    "status: {s:?} is not one of {}",
                    ChainStatus::names().join(", ")
                ),
            );
        }
    }
    let page = q.page.unwrap_or(0);
    let listing = match state
        .store
        .chain_listing(status.as_deref(), page, PER_PAGE)
        .await
    {
        Ok(l) => l,
        Err(e) => return store_error(e),
    };
    let pages = (listing.total as u32).div_ceil(PER_PAGE).max(1);
    let all_count: i64 = listing.by_status.values().sum();
    render_page(
        "chains.html",
        q.fragment.as_deref(),
        context! {
            title => "Chains",
            nav => "chains",
            viewer => viewer_ctx(&viewer),
            listing => listing,
            all_count => all_count,
            status => status,
            statuses => ChainStatus::names(),
            page => page,
            pages => pages,
        },
    )
}

/// A stage as its box and progress line show it.
#[derive(Serialize)]
struct StageView<'a> {
    id: &'a str,
    name: &'a str,
    kind: StageKind,
    status: StageStatus,
    attempt: i64,
    failures: i64,
    max_attempts: i64,
    last_error: Option<&'a str>,
    /// What its worker must have (`[placement]`), as text; empty: any worker.
    requires: Vec<String>,
    /// Why it waits for a worker that meets `requires`.
    waiting: Option<&'a str>,
    cached: bool,
    /// Its evaluations (issue 19) in a line: how many are scored, which workers run them.
    evaluations: Option<String>,
    progress: &'a StageProgress,
    /// Percent done, 0–100.
    percent: f64,
    eta: Option<String>,
}

/// The chain drawn as models and the stages between them: S1 under the first model, then per
/// teacher → student pair its S2/S4 and S3.
#[derive(Serialize)]
struct Link<'a> {
    from: &'a str,
    to: &'a str,
    stages: Vec<&'a StageView<'a>>,
}

#[derive(Deserialize)]
pub struct ChainQuery {
    /// The stage whose learning curves are shown first.
    stage: Option<String>,
    fragment: Option<String>,
}

pub async fn chain(
    State(state): State<AppState>,
    viewer: Viewer,
    Path(id): Path<String>,
    Query(q): Query<ChainQuery>,
) -> Response {
    if Uuid::parse_str(&id).is_err() {
        return page_error(
            StatusCode::UNPROCESSABLE_ENTITY,
            &format!("id: {id:?} is not a chain id (a UUID)"),
        );
    }
    let loaded = async {
        let detail = state.store.chain_detail(&id).await?;
        let report = state.store.chain_report(&detail).await?;
        let progress = state.store.stage_progress(&detail).await?;
        let mut checkpoints = Vec::new();
        for s in &detail.stages {
            checkpoints.push((
                s.name.clone(),
                shown_checkpoints(state.store.stage_checkpoints(&s.id).await?),
            ));
        }
        Ok::<_, StoreError>((detail, report, progress, checkpoints))
    };
    let (detail, report, progress, checkpoints) = match loaded.await {
        Ok(x) => x,
        Err(e) => return store_error(e),
    };
    let stages = stage_views(&detail, &progress);
    let models = chain_models(&detail);
    let first: Vec<&StageView> = stages.iter().filter(|s| s.kind == StageKind::S1).collect();
    let links: Vec<Link> = models
        .windows(2)
        .map(|pair| Link {
            from: &pair[0],
            to: &pair[1],
            stages: detail
                .stages
                .iter()
                .zip(&stages)
                .filter(|(s, _)| {
                    s.teacher == pair[0] && s.student.as_deref() == Some(pair[1].as_str())
                })
                .map(|(_, v)| v)
                .collect(),
        })
        .collect();
    let selected = q
        .stage
        .filter(|s| detail.stages.iter().any(|st| &st.id == s))
        .or_else(|| {
            let pick = |status| detail.stages.iter().rfind(|s| s.status == status);
            pick(StageStatus::Running)
                .or_else(|| pick(StageStatus::Succeeded))
                .or(detail.stages.first())
                .map(|s| s.id.clone())
        });
    let finished = detail.chain.status.is_final();
    render_page(
        "chain.html",
        q.fragment.as_deref(),
        context! {
            title => detail.chain.name.clone(),
            nav => "chains",
            viewer => viewer_ctx(&viewer),
            chain => &detail.chain,
            finished => finished,
            models => models,
            first => first,
            links => links,
            stages => &stages,
            report => &report,
            checkpoints => checkpoints,
            selected => selected,
        },
    )
}

/// The checkpoints worth listing: every best and last one, and only the newest resume
/// checkpoint per model (a stage writes one every `resume_every` iterations).
fn shown_checkpoints(all: Vec<Checkpoint>) -> Vec<Checkpoint> {
    let mut newest_resume: HashMap<String, usize> = HashMap::new();
    for (i, c) in all.iter().enumerate() {
        if c.kind == CheckpointKind::Resume {
            newest_resume.insert(c.model.clone(), i);
        }
    }
    all.into_iter()
        .enumerate()
        .filter(|(i, c)| c.kind != CheckpointKind::Resume || newest_resume.get(&c.model) == Some(i))
        .map(|(_, c)| c)
        .collect()
}

fn stage_views<'a>(
    detail: &'a ChainDetail,
    progress: &'a HashMap<String, StageProgress>,
) -> Vec<StageView<'a>> {
    static NONE: StageProgress = StageProgress {
        iteration: 0,
        total: 0,
        rate: None,
        eta_seconds: None,
        worker: None,
    };
    detail
        .stages
        .iter()
        .map(|s| {
            let p = progress.get(&s.id).unwrap_or(&NONE);
            StageView {
                id: &s.id,
                name: &s.name,
                kind: s.kind,
                status: s.status,
                attempt: s.attempt,
                failures: s.failures,
                max_attempts: s.max_attempts,
                last_error: s.last_error.as_deref(),
                requires: s.requires.iter().map(ToString::to_string).collect(),
                waiting: s.waiting.as_deref(),
                cached: s.cached_from.is_some(),
                evaluations: evaluations_line(&s.evaluations),
                progress: p,
                percent: if p.total > 0 {
                    (p.iteration as f64 / p.total as f64 * 100.0).clamp(0.0, 100.0)
                } else {
                    0.0
                },
                eta: p.eta_seconds.map(duration),
            }
        })
        .collect()
}

/// "3 of 4 evaluations scored, running on w2" (and how many failed or were discarded);
/// `None` for a stage without evaluations.
fn evaluations_line(evaluations: &[StageEvaluation]) -> Option<String> {
    if evaluations.is_empty() {
        return None;
    }
    let count =
        |status: EvaluationStatus| evaluations.iter().filter(|e| e.status == status).count();
    let counted = evaluations.len() - count(EvaluationStatus::Discarded);
    let mut line = format!(
        "{} of {counted} evaluations scored",
        count(EvaluationStatus::Done)
    );
    let mut running: Vec<&str> = evaluations
        .iter()
        .filter(|e| e.status == EvaluationStatus::Running)
        .filter_map(|e| e.worker.as_deref())
        .collect();
    running.sort_unstable();
    running.dedup();
    if !running.is_empty() {
        line.push_str(&format!(", running on {}", running.join(", ")));
    }
    let reused = evaluations
        .iter()
        .filter(|e| e.reused_from.is_some())
        .count();
    if reused > 0 {
        line.push_str(&format!(", {reused} reused from earlier scores"));
    }
    let waiting: Vec<&str> = evaluations
        .iter()
        .filter_map(|e| e.waiting.as_deref())
        .collect();
    if let Some(why) = waiting.first() {
        line.push_str(&format!(", {} queued, {why}", waiting.len()));
    }
    for (status, word) in [
        (EvaluationStatus::Failed, "given up"),
        (EvaluationStatus::Discarded, "discarded (redone)"),
    ] {
        let n = count(status);
        if n > 0 {
            line.push_str(&format!(", {n} {word}"));
        }
    }
    Some(line)
}

#[derive(Deserialize)]
pub struct FragmentQuery {
    fragment: Option<String>,
}

pub async fn workers(
    State(state): State<AppState>,
    viewer: Viewer,
    Query(q): Query<FragmentQuery>,
) -> Response {
    let offline_after = ms(state.config.lease_duration);
    match state.store.worker_rows(offline_after).await {
        Ok(workers) => render_page(
            "workers.html",
            q.fragment.as_deref(),
            context! {
                title => "Workers",
                nav => "workers",
                viewer => viewer_ctx(&viewer),
                workers => workers,
            },
        ),
        Err(e) => store_error(e),
    }
}

/// What an admin can do to a chain from its page.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verb {
    Cancel,
    Pause,
    Resume,
    Retry,
}

/// `POST /chains/{id}/{verb}` from the page's buttons: does it, then back to the chain.
pub async fn act(
    State(state): State<AppState>,
    _: AdminViewer,
    Path((id, verb)): Path<(Uuid, Verb)>,
) -> Response {
    let id = id.to_string();
    let store = &state.store;
    let done = match verb {
        Verb::Cancel => store.cancel_chain(&id).await,
        Verb::Pause => store.pause_chain(&id).await,
        Verb::Resume => store.resume_chain(&id).await,
        Verb::Retry => store.retry_chain(&id).await.map(|_| ()),
    };
    match done {
        Ok(()) => {
            tracing::info!(%id, ?verb, "chain changed from the dashboard");
            (StatusCode::SEE_OTHER, [(LOCATION, format!("/chains/{id}"))]).into_response()
        }
        Err(e) => store_error(e),
    }
}

#[derive(Deserialize)]
pub struct CompareQuery {
    /// Every chain carrying this tag.
    tag: Option<String>,
    /// Chains by id, comma-separated.
    ids: Option<String>,
}

/// A bar chart of one table (β and KD kind, as the paper plots them): per row the student's
/// val_unseen SR and SPL, geometry computed here so the template only draws.
#[derive(Serialize)]
struct Chart {
    table: String,
    width: usize,
    bars: Vec<ChartBar>,
}

#[derive(Serialize)]
struct ChartBar {
    label: String,
    x: usize,
    sr: f64,
    spl: f64,
    /// Bar heights in pixels (100 % = [`CHART_HEIGHT`]).
    sr_h: f64,
    spl_h: f64,
}

const CHART_HEIGHT: f64 = 160.0;
const BAR_SLOT: usize = 64;

fn chart(t: &Table) -> Chart {
    let bars: Vec<ChartBar> = t
        .rows
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let unseen = r.metrics.get("val_unseen");
            let get = |m: &str| unseen.and_then(|s| s.get(m)).map_or(0.0, |s| s.mean);
            let (sr, spl) = (get("sr"), get("spl"));
            ChartBar {
                label: r.label.clone(),
                x: i * BAR_SLOT,
                sr,
                spl,
                sr_h: sr.clamp(0.0, 1.0) * CHART_HEIGHT,
                spl_h: spl.clamp(0.0, 1.0) * CHART_HEIGHT,
            }
        })
        .collect();
    Chart {
        table: t.table.clone(),
        width: bars.len().max(1) * BAR_SLOT,
        bars,
    }
}

/// The paper's ablation tables ([`icod_api::compare`]) over the chains of a tag or a list of
/// ids, as `icod compare` lays them out, with the β and KD-kind tables also drawn as charts.
pub async fn compare(
    State(state): State<AppState>,
    viewer: Viewer,
    Query(q): Query<CompareQuery>,
) -> Response {
    let mut ids: Vec<String> = q
        .ids
        .iter()
        .flat_map(|s| s.split(','))
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect();
    if let Some(bad) = ids.iter().find(|id| Uuid::parse_str(id).is_err()) {
        return page_error(
            StatusCode::UNPROCESSABLE_ENTITY,
            &format!("ids: {bad:?} is not a chain id (a UUID)"),
        );
    }
    let tag = q.tag.filter(|t| !t.trim().is_empty());
    let loaded = async {
        if let Some(tag) = &tag {
            for id in state.store.chains_tagged(tag).await? {
                if !ids.contains(&id) {
                    ids.push(id);
                }
            }
        }
        let mut chains = Vec::with_capacity(ids.len());
        for id in &ids {
            let detail = state.store.chain_detail(id).await?;
            let report = state.store.chain_report(&detail).await?;
            chains.push(ChainWithReport { detail, report });
        }
        Ok::<_, StoreError>(chains)
    };
    let chains = match loaded.await {
        Ok(c) => c,
        Err(e) => return store_error(e),
    };
    let mut results = Vec::new();
    let mut left_out = Vec::new();
    for chain in &chains {
        match StudentResult::of(chain) {
            Ok(Some(r)) => results.push(r),
            Ok(None) => left_out.push(&chain.detail.chain),
            Err(e) => {
                return page_error(
                    StatusCode::INTERNAL_SERVER_ERROR,
                    &format!("chain {}: its stored spec: {e}", chain.detail.chain.id),
                )
            }
        }
    }
    let tables = match tables(&results) {
        Ok(t) => t,
        Err(e) => return page_error(StatusCode::INTERNAL_SERVER_ERROR, &e.to_string()),
    };
    let charts: Vec<Chart> = tables
        .iter()
        .filter(|t| t.table == "beta" || t.table == "kd-kind")
        .map(chart)
        .collect();
    render_page(
        "compare.html",
        None,
        context! {
            title => "Compare",
            nav => "compare",
            viewer => viewer_ctx(&viewer),
            tag => tag,
            ids => q.ids.unwrap_or_default(),
            asked => !chains.is_empty(),
            tables => tables.iter().map(|t| context! {
                table => &t.table,
                title => icod_api::compare::title(&t.table),
                rows => t.rows.iter().map(|r| context! {
                    label => icod_api::compare::shown(&t.table, &r.label),
                    runs => r.runs,
                    metrics => &r.metrics,
                }).collect::<Vec<_>>(),
            }).collect::<Vec<_>>(),
            charts => charts,
            chart_height => CHART_HEIGHT,
            left_out => left_out,
        },
    )
}
