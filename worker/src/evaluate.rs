//! One leased evaluation on this worker (issue 19): the candidate checkpoint fetched into the
//! blob cache, scored on its split with the stage's dataset and evaluation settings on a
//! blocking thread, the scores (or the failure) reported. A heartbeat holds the evaluation
//! meanwhile; the opened dataset is kept for the next evaluation of the same spec, which is
//! the common case (a stage's candidates come one after another).

use std::sync::Arc;
use std::time::{Duration, Instant};

use icod_api::evaluation::{EvaluationGrant, Scores};
use icod_api::stage::StageConfig;
use icod_distill::env::Dataset;
use icod_distill::train::checkpoint::load_model;
use icod_distill::train::data::open_dataset;
use icod_distill::train::validation::evaluate_split;
use tokio_util::sync::CancellationToken;

use crate::client::Client;
use crate::heartbeat::{heartbeat, periods, Flags};
use crate::retry::retry;
use crate::transfer::fetch_into_cache;
use crate::worker::WorkerOptions;

/// The dataset the last evaluation opened, by its spec (as JSON).
#[derive(Default)]
pub(crate) struct DatasetCache {
    spec: String,
    dataset: Option<Arc<Dataset>>,
}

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
    let spec = serde_json::to_string(&config.dataset)?;
    let cached = datasets.dataset.clone().filter(|_| datasets.spec == spec);
    let (cache, data_root) = (opts.cache.join("data"), opts.data_root.clone());
    let split = grant.split.clone();
    let settings = config.settings.clone();
    let dataset_spec = config.dataset.clone();
    let (scores, dataset) = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
        let dataset = match cached {
            Some(d) => d,
            None => Arc::new(
                open_dataset(&dataset_spec, &cache, &data_root)
                    .map_err(|e| anyhow::anyhow!("the stage's dataset: {e:#}"))?,
            ),
        };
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
    .await
    .map_err(|e| anyhow::anyhow!("the evaluation panicked: {e}"))??;
    datasets.spec = spec;
    datasets.dataset = Some(dataset);
    Ok(scores)
}
