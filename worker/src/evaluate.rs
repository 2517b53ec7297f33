//! One leased evaluation on this worker (issue 19): the candidate checkpoint fetched into the
//! blob cache, scored on its split with the stage's dataset and evaluation settings on a
//! thread of its own at the lowest CPU priority, the scores (or the failure) reported. A heartbeat holds the evaluation
//! meanwhile. The dataset is the worker's one open dataset ([`crate::datasets`]), shared with
//! the stage it trained last.

use std::sync::Arc;
use std::time::{Duration, Instant};

use icod_api::evaluation::{EvaluationGrant, Scores};
use icod_api::stage::StageConfig;
use icod_distill::train::checkpoint::load_model;
use icod_distill::train::validation::evaluate_split;
use tokio_util::sync::CancellationToken;

use crate::client::Client;
use crate::datasets::{open_shared, DatasetCache};
use crate::heartbeat::{heartbeat, periods, Flags};
use crate::retry::retry;
use crate::transfer::fetch_into_cache;
use crate::worker::WorkerOptions;

/// Runs `grant` and reports how it went. Errors are reported to the server, which queues the
/// evaluation again (or gives it up); a lost or canceled hold reports nothing.
pub(crate) async fn run_evaluation(
    client: &Client,
    opts: &WorkerOptions,
    grant: EvaluationGrant,
    datasets: &mut DatasetCache,
    shutdown: &CancellationToken,
) {
    tracing::info!(evaluation = %grant.id, stage = %grant.stage, model = %grant.model,
                   iteration = grant.iteration, split = %grant.split, "evaluation leased");
    let flags = Arc::new(Flags::default());
    let (every, period) = periods(grant.heartbeat_ms);
    let done = CancellationToken::new();
    let beat = tokio::spawn(heartbeat(
        client.clone(),
        format!("/api/v1/evaluations/{}/heartbeat", grant.id),
        every,
        period,
        flags.clone(),
        done.clone(),
    ));
    let started = Instant::now();
    let scored = score(client, opts, &grant, datasets, period).await;
    done.cancel();
    let _ = beat.await;
    if flags.canceled() || flags.lost() || shutdown.is_cancelled() {
        tracing::warn!(evaluation = %grant.id, canceled = flags.canceled(), lost = flags.lost(),
                       "evaluation stopped: it is no longer held here");
        return;
    }
    let deadline = Some(Instant::now() + period);
    match scored {
        Ok(scores) => {
            let r = retry("reporting an evaluation", deadline, None, || {
                client.evaluation_result(&grant.id, &scores)
            })
            .await;
            match r {
                Ok(_) => tracing::info!(evaluation = %grant.id, sr = scores.sr, spl = scores.spl,
                                        seconds = started.elapsed().as_secs_f64(),
                                        "evaluation scored"),
                Err(e) => tracing::error!(evaluation = %grant.id, error = %e,
                                          "reporting the scores failed; the evaluation expires"),
            }
        }
        Err(e) => {
            let message = format!("{e:#}");
            tracing::error!(evaluation = %grant.id, error = %message, "evaluation failed");
            if let Err(e) = retry("failing an evaluation", deadline, None, || {
                client.evaluation_fail(&grant.id, &message)
            })
            .await
            {
                tracing::error!(error = %e, "reporting the failure failed");
            }
        }
    }
}

/// Fetches the candidate and the dataset, and scores it: greedy rollouts over (up to
/// `eval_episodes` of) the split, as a trainer validating in place would have.
async fn score(
    client: &Client,
    opts: &WorkerOptions,
    grant: &EvaluationGrant,
    datasets: &mut DatasetCache,
    period: Duration,
) -> anyhow::Result<Scores> {
    let config: StageConfig = serde_json::from_value(grant.config.clone())
        .map_err(|e| anyhow::anyhow!("the stage's config does not parse: {e}"))?;
    let candidate = fetch_into_cache(
        client,
        &opts.cache,
        &grant.blob,
        &grant.id,
        &grant.sha256,
        Instant::now() + period,
    )
    .await?;
    let cached = datasets.get(&config.dataset);
    let (cache, data_root) = (opts.cache.join("data"), opts.data_root.clone());
    let split = grant.split.clone();
    let settings = config.settings.clone();
    let dataset_spec = config.dataset.clone();
    let (scores, dataset) = in_background(move || -> anyhow::Result<_> {
        let dataset = open_shared(cached, &dataset_spec, &cache, &data_root)
            .map_err(|e| anyhow::anyhow!("the stage's dataset: {e:#}"))?;
        let model = load_model(&candidate)?;
        let (summary, _) = evaluate_split(
            &model.agent,
            &dataset,
            &split,
            settings.eval_batch_size,
            settings.eval_episodes,
            false,
        )?;
        Ok((summary.scores(), dataset))
    })
    .await??;
    datasets.keep(&config.dataset, dataset);
    Ok(scores)
}

/// Runs `work` on a thread of its own at the lowest CPU priority (nice 19; the threads it
/// starts inherit it), so that on a machine shared with a trainer, an evaluation takes only
/// the cycles the trainer leaves (issue 19: on the demo's two cores, two workers at equal
/// priority made the chain slower than one, the evaluations' cycles taken from S1's training).
/// Alone on the machine it runs at full speed. A thread of its own, not tokio's blocking pool:
/// a priority only ever lowers without privileges, and pool threads run stages later.
async fn in_background<T: Send + 'static>(
    work: impl FnOnce() -> T + Send + 'static,
) -> anyhow::Result<T> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    std::thread::Builder::new()
        .name("icod-evaluation".into())
        .spawn(move || {
            lower_priority();
            let _ = tx.send(work());
        })
        .map_err(|e| anyhow::anyhow!("starting the evaluation's thread: {e}"))?;
    rx.await
        .map_err(|_| anyhow::anyhow!("the evaluation panicked"))
}

/// Lowers the calling thread's CPU priority to nice 19 (Linux's nice is per thread, and
/// `setpriority(PRIO_PROCESS, 0, …)` sets the caller's); elsewhere a no-op.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: setpriority reads only its arguments.
        let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 19) };
        if rc != 0 {
            tracing::debug!(error = %std::io::Error::last_os_error(),
                            "could not lower the evaluation's priority");
        }
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::in_background;

    fn my_nice() -> i32 {
        // SAFETY: getpriority reads only its arguments.
        unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) }
    }

    #[tokio::test]
    async fn an_evaluation_runs_at_the_lowest_priority_and_its_caller_keeps_its_own() {
        let before = my_nice();
        let (inside, started) = in_background(|| {
            let started = std::thread::spawn(my_nice).join().expect("a thread");
            (my_nice(), started)
        })
        .await
        .expect("the work ran");
        assert_eq!(inside, 19);
        assert_eq!(started, 19, "threads the work starts inherit the priority");
        assert_eq!(my_nice(), before);
    }

    #[tokio::test]
    async fn a_panicking_evaluation_is_an_error() {
        let err = in_background(|| -> u8 { panic!("boom") })
            .await
            .expect_err("a panic");
        assert!(err.to_string().contains("panicked"), "{err}");
    }
}
