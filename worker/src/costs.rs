//! What a finished stage's models cost, measured on this worker: FPS, parameters, FLOPs, and
//! the stage's peak memory, sent as metrics for the dashboard.

use std::collections::HashMap;
use std::sync::{LazyLock, Mutex, PoisonError};

use icod_api::agent::AgentConfig;
use icod_api::flops::{flops_per_step, PAPER_SETTING};
use icod_api::metric::MetricKey;
use icod_distill::model::steps_per_second;
use icod_distill::train::checkpoint::read_config;
use icod_distill::train::memory::peak_rss_mib;
use icod_distill::train::{CheckpointKind, MetricPoint, Reporter};

use crate::reporter::WorkerReporter;
use crate::transfer::Output;

/// How long a model's decision steps are timed for its `{model}/fps` point, in seconds.
const FPS_SECONDS: f64 = 0.5;

/// Measured decision steps per second at batch 1, by model config (as JSON). FPS depends only on
/// the architecture, not the weights, so each architecture is timed once per worker process: a
/// chain whose models share a preset, or a model that several stages output, measures once.
static FPS_BY_CONFIG: LazyLock<Mutex<HashMap<String, f64>>> = LazyLock::new(Default::default);

/// Decision steps per second at batch 1 of the architecture `cfg` on this machine, timed on
/// first use (see [`FPS_BY_CONFIG`]).
fn measured_fps(cfg: &AgentConfig) -> anyhow::Result<f64> {
    let key = serde_json::to_string(cfg)?;
    let cached = FPS_BY_CONFIG
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .get(&key)
        .copied();
    if let Some(fps) = cached {
        return Ok(fps);
    }
    let fps = steps_per_second(cfg, 1, FPS_SECONDS)?;
    FPS_BY_CONFIG
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert(key, fps);
    Ok(fps)
}

/// After a stage has finished, for every model it outputs (its best checkpoint, else its
/// last): sends `{model}/fps` (decision steps per second at batch 1, measured on this worker)
/// and `{model}/params_m` (parameters in millions) at the stage's last iteration, through the
/// reporter like any other metric, so they are flushed before the lease is completed.
///
/// The server's dashboard reads these points from its database for the models' speed and size:
/// the server has no candle, so it cannot time a model itself. Informational only: a model that
/// cannot be measured is logged and skipped, never failing a stage that trained fine.
pub(crate) fn report_model_costs(
    outputs: &[Output],
    iteration: usize,
    reporter: &mut WorkerReporter,
) {
    if reporter.lease_ended() {
        return;
    }
    let mut points = Vec::new();
    // N.B. per model its best checkpoint, else its last (a trained model whose best the
    // server picks from its evaluations): the architecture, which is all that is timed, is
    // the same in both.
    let handed_on = outputs.iter().filter(|o| {
        o.kind == CheckpointKind::Best
            || (o.kind == CheckpointKind::Last
                && !outputs
                    .iter()
                    .any(|b| b.model == o.model && b.kind == CheckpointKind::Best))
    });
    for o in handed_on {
        let measured = read_config(&o.file)
            .map_err(anyhow::Error::new)
            .and_then(|cfg| {
                let gflops = flops_per_step(&cfg, PAPER_SETTING).total() as f64 / 1e9;
                Ok((measured_fps(&cfg)?, cfg.param_count(), gflops))
            });
        let (fps, params, gflops) = match measured {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!(model = %o.model, error = %e, "measuring the model's FPS failed");
                continue;
            }
        };
        tracing::info!(model = %o.model, fps, "model timed");
        let costs = [
            ("fps", fps),
            ("params_m", params as f64 / 1e6),
            ("gflops", gflops),
        ];
        for (metric, value) in costs {
            let key = MetricKey::cost(&o.model, metric).expect("one of icod_api::metric::COSTS");
            points.push(MetricPoint {
                iteration,
                key: key.to_string(),
                value,
            });
        }
    }
    if let Err(e) = reporter.metrics(&points) {
        tracing::warn!(error = %e, "sending the models' FPS failed");
    }
}

/// After a stage has finished: its `peak_rss_mib`, the worker process's peak resident memory
/// while the stage ran (the peak is reset when it starts), so a lab sees what a stage needs
/// before it sizes machines. Informational, like the costs.
pub(crate) fn report_peak_rss(iteration: usize, reporter: &mut WorkerReporter) {
    let Some(mib) = peak_rss_mib() else {
        return;
    };
    let point = MetricPoint {
        iteration,
        key: "peak_rss_mib".into(),
        value: mib,
    };
    if let Err(e) = reporter.metrics(&[point]) {
        tracing::warn!(error = %e, "sending the stage's peak memory failed");
    }
}
