//! `icod watch ID`: a chain's progress, live, from the server's event stream.
//!
//! The stream (`GET /api/v1/events`) says *that* something changed; the numbers shown (status,
//! iteration, loss, val_unseen SR) are read from the API. The stream is opened before the
//! chain is read, so no change between the two is missed; and since the server's event ids
//! are no resume cursor, a reconnect (or a `lagged` event) reads the chain again.
//!
//! On a terminal every stage has a progress bar. Without one (`icod demo >log`, CI) a log
//! must stay readable: a stage gets a line when its status changes, one per validation (its
//! val_unseen SR and SPL), and while it runs at most one progress line every
//! [`PROGRESS_EVERY`] ([`LinePolicy`]).

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use icod_api::metric::MetricKey;
use icod_api::status::{ChainStatus, StageStatus};
use icod_api::views::{ChainDetail, Stage};
use icod_worker::Client;
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::common::{block_on, ServerOpts};

#[derive(Debug, Args)]
pub struct WatchArgs {
    /// The chain's id.
    pub id: String,
    #[command(flatten)]
    pub server: ServerOpts,
}

/// How a chain ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ending {
    Succeeded,
    /// `failed` or `canceled`.
    Unsuccessful(String),
}

impl Ending {
    fn of(status: ChainStatus) -> Option<Ending> {
        match status {
            ChainStatus::Succeeded => Some(Ending::Succeeded),
            ChainStatus::Failed | ChainStatus::Canceled => {
                Some(Ending::Unsuccessful(status.to_string()))
            }
            _ => None,
        }
    }

    /// The process exit code `icod watch` ends with.
    pub fn exit_code(&self) -> i32 {
        match self {
            Ending::Succeeded => 0,
            Ending::Unsuccessful(_) => 1,
        }
    }
}

pub fn run(args: WatchArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    let ending = block_on(watch(&client, &args.id, Out::Stderr))?;
    std::process::exit(ending.exit_code());
}

/// Metrics are read at most this often per stage, however many progress events arrive.
const METRICS_EVERY: Duration = Duration::from_secs(1);
/// The chain is read again this often even without events: a safety net for a stream that
/// went quiet (a server restarted under us).
const REFRESH_EVERY: Duration = Duration::from_secs(5);
/// Without a terminal, a running stage's progress line is printed at most this often.
const PROGRESS_EVERY: Duration = Duration::from_secs(30);

/// A stage's newest validation on val_unseen: the iteration it ran at, SR and SPL.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Validation {
    iteration: i64,
    sr: f64,
    spl: Option<f64>,
}

/// What is shown for one stage.
struct StageView {
    name: String,
    status: StageStatus,
    student: Option<String>,
    total: Option<u64>,
    iteration: Option<i64>,
    loss: Option<f64>,
    validation: Option<Validation>,
    /// The first iteration seen in this watch and when: the ETA's rate is measured from it.
    first: Option<(i64, Instant)>,
    metrics_read: Option<Instant>,
    lines: LinePolicy,
    bar: Option<ProgressBar>,
}

impl StageView {
    fn new(s: &Stage) -> Self {
        let total = s.stage_config().ok().map(|c| c.settings.iterations as u64);
        Self::unread(&s.name, s.status, s.student.as_deref(), total)
    }

    /// A stage of which nothing has been read yet but its status and iteration count.
    fn unread(name: &str, status: StageStatus, student: Option<&str>, total: Option<u64>) -> Self {
        StageView {
            name: name.to_string(),
            status,
            student: student.map(String::from),
            total,
            iteration: None,
            loss: None,
            validation: None,
            first: None,
            metrics_read: None,
            lines: LinePolicy::default(),
            bar: None,
        }
    }

    /// The val_unseen metric `name` of the model shown: the student (the one being made),
    /// else S1's.
    fn val_key(&self, name: &str) -> String {
        MetricKey::validation(self.student.as_deref(), "val_unseen", name)
            .map_or_else(|| format!("val_unseen/{name}"), |k| k.to_string())
    }

    fn eta(&self) -> Option<Duration> {
        let (it0, t0) = self.first?;
        let it = self.iteration?;
        let total = self.total? as i64;
        let done = it - it0;
        if done <= 0 || it >= total {
            return None;
        }
        let per = t0.elapsed().as_secs_f64() / done as f64;
        Some(Duration::from_secs_f64(per * (total - it) as f64))
    }

    fn message(&self) -> String {
        let mut msg = self.status.to_string();
        if let Some(l) = self.loss {
            msg.push_str(&format!("  loss {l:.3}"));
        }
        if let Some(v) = self.validation {
            msg.push_str(&format!("  val_unseen SR {:.1}%", v.sr * 100.0));
        }
        msg
    }

    fn line(&self) -> String {
        let progress = match (self.iteration, self.total) {
            (Some(i), Some(t)) => format!("{i}/{t}"),
            (None, Some(t)) => format!("-/{t}"),
            (Some(i), None) => i.to_string(),
            (None, None) => "-".into(),
        };
        let eta = self
            .eta()
            .map_or("-".into(), |d| format!("{}s", d.as_secs()));
        let mut line = format!(
            "{:<12} {:<10} it {:<11} eta {:<6}",
            self.name, self.status, progress, eta
        );
        if let Some(l) = self.loss {
            line.push_str(&format!(" loss {l:.3}"));
        }
        if let Some(v) = self.validation {
            line.push_str(&format!(" val_unseen SR {:.1}%", v.sr * 100.0));
        }
        line
    }

    fn validation_line(&self, v: &Validation) -> String {
        let model = self
            .student
            .as_deref()
            .map_or(String::new(), |m| format!(" {m}"));
        let spl = v
            .spl
            .map_or(String::new(), |spl| format!(" SPL {:.1}%", spl * 100.0));
        format!(
            "{:<12} validation at it {}:{model} val_unseen SR {:.1}%{spl}",
            self.name,
            v.iteration,
            v.sr * 100.0
        )
    }
}

/// Which lines a stage gets without a terminal: its status whenever it changes, each new
/// validation once, and while it runs a progress line at most every [`PROGRESS_EVERY`] (a
/// status line counts as one). The clock is passed in, so the policy is tested without
/// waiting.
#[derive(Debug, Default)]
struct LinePolicy {
    status: Option<StageStatus>,
    validation: Option<i64>,
    progress_at: Option<Instant>,
    progress_line: String,
}

impl LinePolicy {
    /// The lines due for `sv` at `now`, in the order to print them.
    fn due(&mut self, sv: &StageView, now: Instant) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(v) = sv
            .validation
            .filter(|v| self.validation != Some(v.iteration))
        {
            self.validation = Some(v.iteration);
            out.push(sv.validation_line(&v));
        }
        let line = sv.line();
        if self.status != Some(sv.status) {
            self.status = Some(sv.status);
            self.progress_at = Some(now);
            out.push(line.clone());
        } else if sv.status == StageStatus::Running
            && line != self.progress_line
            && self
                .progress_at
                .is_none_or(|t| now.duration_since(t) >= PROGRESS_EVERY)
        {
            self.progress_at = Some(now);
            out.push(line.clone());
        }
        if out.last() == Some(&line) {
            self.progress_line = line;
        }
        out
    }
}

/// Where a watch writes. `icod demo` talks to its user on stdout (`icod demo >log` keeps the
/// story); `icod submit --watch` keeps stdout for the chain's id, which scripts read, and
/// `icod watch` does as it does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Out {
    Stdout,
    Stderr,
}

impl Out {
    fn is_terminal(self) -> bool {
        match self {
            Out::Stdout => std::io::stdout().is_terminal(),
            Out::Stderr => std::io::stderr().is_terminal(),
        }
    }

    fn draw_target(self) -> ProgressDrawTarget {
        match self {
            Out::Stdout => ProgressDrawTarget::stdout(),
            Out::Stderr => ProgressDrawTarget::stderr(),
        }
    }

    /// Writes one line to this stream.
    pub fn line(self, line: &str) {
        match self {
            Out::Stdout => println!("{line}"),
            Out::Stderr => eprintln!("{line}"),
        }
    }
}

/// One bar per stage when `out` is a terminal, else plain lines on it.
struct View {
    stages: BTreeMap<String, StageView>,
    order: Vec<String>,
    bars: Option<MultiProgress>,
    out: Out,
}

impl View {
    fn new(chain: &ChainDetail, out: Out) -> Self {
        let bars = out
            .is_terminal()
            .then(|| MultiProgress::with_draw_target(out.draw_target()));
        let mut view = View {
            stages: BTreeMap::new(),
            order: Vec::new(),
            bars,
            out,
        };
        for s in &chain.stages {
            let mut sv = StageView::new(s);
            if let Some(m) = &view.bars {
                let bar = m.add(ProgressBar::new(sv.total.unwrap_or(0)));
                bar.set_style(
                    ProgressStyle::with_template(
                        "{prefix:>12} [{bar:30}] {pos}/{len} it  eta {eta}  {msg}",
                    )
                    .expect("valid template")
                    .progress_chars("=> "),
                );
                bar.set_prefix(s.name.clone());
                sv.bar = Some(bar);
            }
            view.order.push(s.id.clone());
            view.stages.insert(s.id.clone(), sv);
        }
        view
    }

    /// Takes the statuses of a fresh read of the chain.
    fn update_chain(&mut self, chain: &ChainDetail) {
        for s in &chain.stages {
            if let Some(sv) = self.stages.get_mut(&s.id) {
                sv.status = s.status;
            }
        }
    }

    fn show(&mut self, stage_id: &str) {
        let Some(sv) = self.stages.get_mut(stage_id) else {
            return;
        };
        if let Some(bar) = &sv.bar {
            if let Some(i) = sv.iteration {
                bar.set_position(i.max(0) as u64);
            }
            if sv.status == StageStatus::Succeeded {
                bar.set_position(sv.total.unwrap_or(0));
            }
            bar.set_message(sv.message());
            if sv.status.is_final() {
                bar.finish();
            }
            return;
        }
        let mut lines = std::mem::take(&mut sv.lines);
        for line in lines.due(sv, Instant::now()) {
            self.out.line(&line);
        }
        sv.lines = lines;
    }

    fn show_all(&mut self) {
        for id in self.order.clone() {
            self.show(&id);
        }
    }

    fn finish(&self) {
        if let Some(m) = &self.bars {
            for sv in self.stages.values() {
                if let Some(b) = &sv.bar {
                    if !b.is_finished() {
                        b.abandon();
                    }
                }
            }
            let _ = m.clear();
        }
    }
}

/// Reads the latest loss and SR of a stage (rate-limited by [`METRICS_EVERY`]).
async fn read_metrics(
    client: &Client,
    stage_id: &str,
    sv: &mut StageView,
    iteration: i64,
) -> anyhow::Result<()> {
    sv.iteration = Some(sv.iteration.map_or(iteration, |i| i.max(iteration)));
    if sv.first.is_none() {
        sv.first = Some((iteration, Instant::now()));
    }
    if sv.metrics_read.is_some_and(|t| t.elapsed() < METRICS_EVERY) {
        return Ok(());
    }
    sv.metrics_read = Some(Instant::now());
    let (sr_key, spl_key) = (sv.val_key("sr"), sv.val_key("spl"));
    let reply = match client
        .stage_metrics(stage_id, &["loss", &sr_key, &spl_key], 2)
        .await
    {
        Ok(r) => r,
        // A metric read is cosmetic: a hiccup must not end the watch.
        Err(e) if e.is_transient() => return Ok(()),
        Err(e) => return Err(e.into()),
    };
    if let Some(v) = reply.series.get("loss").and_then(|s| s.values.last()) {
        sv.loss = Some(*v);
    }
    // N.B. SR and SPL are stored in one batch per validation, so their newest points belong
    // to the same iteration; SPL is shown only when it does.
    let last = |key: &str| {
        let s = reply.series.get(key)?;
        Some((*s.iterations.last()?, *s.values.last()?))
    };
    if let Some((iteration, sr)) = last(&sr_key) {
        let spl = last(&spl_key)
            .filter(|(i, _)| *i == iteration)
            .map(|(_, v)| v);
        sv.validation = Some(Validation { iteration, sr, spl });
    }
    Ok(())
}

/// One SSE block: its `event:` name and its `data:` lines joined.
fn parse_block(block: &str) -> (String, String) {
    let mut event = String::from("message");
    let mut data = String::new();
    for line in block.lines() {
        if let Some(v) = line.strip_prefix("event:") {
            event = v.trim().to_string();
        } else if let Some(v) = line.strip_prefix("data:") {
            if !data.is_empty() {
                data.push('\n');
            }
            data.push_str(v.strip_prefix(' ').unwrap_or(v));
        }
    }
    (event, data)
}

/// Acts on one event; `Some` once the chain has ended.
async fn handle_event(
    client: &Client,
    id: &str,
    view: &mut View,
    event: &str,
    data: &str,
) -> anyhow::Result<Option<Ending>> {
    let body: serde_json::Value = match event {
        "chain" | "stage" | "progress" => serde_json::from_str(data)
            .with_context(|| format!("an unreadable {event} event: {data}"))?,
        // Events were missed: read the whole chain again.
        "lagged" => {
            let chain = client.chain(id).await?;
            view.update_chain(&chain);
            view.show_all();
            return Ok(Ending::of(chain.chain.status));
        }
        _ => return Ok(None),
    };
    if body["chain_id"].as_str() != Some(id) {
        return Ok(None);
    }
    match event {
        "chain" => {
            let status = body["status"].as_str().and_then(|s| s.parse().ok());
            return Ok(status.and_then(Ending::of));
        }
        "stage" => {
            let stage_id = body["stage_id"].as_str().unwrap_or_default().to_string();
            if let Some(sv) = view.stages.get_mut(&stage_id) {
                if let Some(status) = body["status"].as_str().and_then(|s| s.parse().ok()) {
                    sv.status = status;
                }
                if sv.status == StageStatus::Succeeded {
                    // The final numbers, whatever the rate limit skipped.
                    sv.metrics_read = None;
                    let it = sv.iteration.unwrap_or(0);
                    read_metrics(client, &stage_id, sv, it).await?;
                }
            }
            view.show(&stage_id);
        }
        _ => {
            let stage_id = body["stage_id"].as_str().unwrap_or_default().to_string();
            let iteration = body["iteration"].as_i64().unwrap_or(0);
            if let Some(sv) = view.stages.get_mut(&stage_id) {
                sv.status = StageStatus::Running;
                read_metrics(client, &stage_id, sv, iteration).await?;
            }
            view.show(&stage_id);
        }
    }
    Ok(None)
}

/// Follows chain `id` until it ends, writing its progress to `out`; returns how it ended.
pub async fn watch(client: &Client, id: &str, out: Out) -> anyhow::Result<Ending> {
    let mut backoff = Duration::from_millis(200);
    let mut view: Option<View> = None;
    loop {
        // N.B. subscribe first, then read: a change in between is then in the stream.
        let stream = client.events().await;
        let chain = client.chain(id).await?;
        let v = view.get_or_insert_with(|| View::new(&chain, out));
        v.update_chain(&chain);
        v.show_all();
        if let Some(end) = Ending::of(chain.chain.status) {
            v.finish();
            out.line(&format!("chain {} {}", chain.chain.id, chain.chain.status));
            return Ok(end);
        }
        let mut resp = match stream {
            Ok(r) => r,
            Err(e) if e.is_transient() => {
                tracing::warn!(error = %e, "event stream unavailable; retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        backoff = Duration::from_millis(200);
        let mut buf = String::new();
        let mut refresh = tokio::time::interval(REFRESH_EVERY);
        refresh.tick().await;
        // `Some(ending)`, or `None` when the stream broke and must be opened again.
        let ended = 'stream: loop {
            tokio::select! {
                chunk = resp.chunk() => {
                    let chunk = match chunk {
                        Ok(Some(c)) => c,
                        Ok(None) | Err(_) => break 'stream None,
                    };
                    buf.push_str(&String::from_utf8_lossy(&chunk).replace("\r\n", "\n"));
                    while let Some(end) = buf.find("\n\n") {
                        let block: String = buf.drain(..end + 2).collect();
                        let (event, data) = parse_block(&block);
                        if let Some(e) = handle_event(client, id, v, &event, &data).await? {
                            break 'stream Some(e);
                        }
                    }
                }
                _ = refresh.tick() => {
                    let chain = client.chain(id).await?;
                    v.update_chain(&chain);
                    v.show_all();
                    if let Some(end) = Ending::of(chain.chain.status) {
                        break 'stream Some(end);
                    }
                }
            }
        };
        if let Some(end) = ended {
            let chain = client.chain(id).await?;
            v.update_chain(&chain);
            v.show_all();
            v.finish();
            out.line(&format!("chain {} {}", chain.chain.id, chain.chain.status));
            return Ok(end);
        }
    }
}

#[cfg(test)]
mod tests;
