//! A chain's report tables, from the database alone: the models table (each model's
//! architecture, cost and validation scores) and, per S3, each model before and after.
//!
//! The rules are `icod report`'s (cli/src/cmd/remote_report.rs), so the dashboard, `GET
//! /api/v1/chains/{id}` and the CLI agree:
//! - a model's row is the checkpoint the chain hands on for it: the best (else last) one of the
//!   last succeeded stage that touched the model;
//! - its scores are the points its stage reported (`{model}/{split}/{metric}`, or
//!   `{split}/{metric}` for S1) at that checkpoint's iteration, which the stage runner recorded
//!   with it: for `best` the validation its one best rule chose (`train::validation` in
//!   icod-distill; not re-derived here), for `last` the final one;
//! - parameters, GFLOPs and FPS are what the worker measured and reported when the stage ended
//!   (`{model}/params_m`, `{model}/gflops`, `{model}/fps`); layers and widths come from the
//!   stage's resolved config.
//!
//! A stage completed from the cache reads its producer's checkpoints and points.

use std::collections::BTreeMap;

use icod_api::agent::{AgentConfig, AgentSpec};
use icod_api::checkpoint::CheckpointKind;
use icod_api::metric::{MetricKey, COSTS, SPLITS, VALIDATION_METRICS};
use icod_api::spec::StageKind;
use icod_api::status::StageStatus;
pub use icod_api::views::{BeforeAfter, ChainReport, ModelRow, S3Row, Scores};

use super::chains::{ChainDetail, Stage};
use super::packs::series_by_key;
use super::{Store, StoreResult};

/// One model's points in one stage: `series[key] = [(iteration, value)]`, ascending.
struct Points {
    /// The model the stage's keys name (`None` in S1, which names none).
    model: Option<String>,
    series: BTreeMap<String, Vec<(i64, f64)>>,
}

impl Points {
    fn value(&self, split: &str, metric: &str, iteration: i64) -> Option<f64> {
        let s = self
            .series
            .get(&MetricKey::validation(self.model.as_deref(), split, metric)?.to_string())?;
        s.iter().find(|(it, _)| *it == iteration).map(|(_, v)| *v)
    }

    fn scores(&self, split: &str, iteration: Option<i64>) -> Option<Scores> {
        let it = iteration?;
        let v = |m| self.value(split, m, it);
        Some(Scores {
            sr: v("sr")?,
            spl: v("spl")?,
            ne: v("ne")?,
            osr: v("osr")?,
            tl: v("tl")?,
            ndtw: v("ndtw")?,
            sdtw: v("sdtw")?,
        })
    }

    /// The newest value of a per-model cost point (`{model}/fps`, …).
    fn cost(&self, model: &str, what: &str) -> Option<f64> {
        self.series
            .get(&MetricKey::cost(model, what)?.to_string())?
            .last()
            .map(|(_, v)| *v)
    }
}

/// The model names of a chain, in chain order (none when its stored spec does not read).
pub(crate) fn chain_models(chain: &ChainDetail) -> Vec<String> {
    chain.chain_spec().map(|s| s.chain).unwrap_or_default()
}

/// The stage whose rows (checkpoints, points) stand for `stage`'s.
fn source(stage: &Stage) -> &str {
    stage.cached_from.as_deref().unwrap_or(&stage.id)
}

fn touches(stage: &Stage, model: &str) -> bool {
    stage.teacher == model || stage.student.as_deref() == Some(model)
}

impl Store {
    /// The report tables of a chain (see the module docs for the rules).
    pub async fn chain_report(&self, chain: &ChainDetail) -> StoreResult<ChainReport> {
        let models = chain_models(chain);
        let mut report = ChainReport::default();
        for model in &models {
            if let Some(row) = self.model_row(chain, model).await? {
                report.models.push(row);
            }
        }
        for stage in chain
            .stages
            .iter()
            .filter(|s| s.kind == StageKind::S3 && s.status == StageStatus::Succeeded)
        {
            let mut rows = Vec::new();
            let checkpoints = self.stage_checkpoints(&stage.id).await?;
            for model in std::iter::once(&stage.teacher).chain(stage.student.as_ref()) {
                let p = self.points(stage, model).await?;
                let best = checkpoints
                    .iter()
                    .rfind(|c| &c.model == model && c.kind == CheckpointKind::Best)
                    .and_then(|c| c.iteration);
                rows.push(BeforeAfter {
                    model: model.clone(),
                    before_seen: p.scores("val_seen", Some(0)),
                    before_unseen: p.scores("val_unseen", Some(0)),
                    after_seen: p.scores("val_seen", best),
                    after_unseen: p.scores("val_unseen", best),
                });
            }
            report.s3.push(S3Row {
                stage: stage.name.clone(),
                models: rows,
            });
        }
        Ok(report)
    }

    async fn model_row(&self, chain: &ChainDetail, model: &str) -> StoreResult<Option<ModelRow>> {
        for stage in chain.stages.iter().rev() {
            if !touches(stage, model) || stage.status != StageStatus::Succeeded {
                continue;
            }
            let all = self.stage_checkpoints(&stage.id).await?;
            let pick = |kind: CheckpointKind| {
                all.iter()
                    .rfind(|c| c.model == model && c.kind == kind)
                    .cloned()
            };
            let Some(checkpoint) =
                pick(CheckpointKind::Best).or_else(|| pick(CheckpointKind::Last))
            else {
                continue;
            };
            let p = self.points(stage, model).await?;
            // The iteration the stage runner chose the checkpoint at (its one best rule);
            // the server does not re-derive it.
            let at = checkpoint.iteration;
            let role = if stage.teacher == model {
                "teacher"
            } else {
                "student"
            };
            // N.B. layers and widths do not depend on the dataset: no need to resolve against it.
            let arch = serde_json::from_value::<AgentSpec>(stage.config[role].clone())
                .ok()
                .and_then(|spec| spec.into_config().ok());
            let field = |f: fn(&AgentConfig) -> usize| arch.as_ref().map(|c| f(c) as u64);
            return Ok(Some(ModelRow {
                model: model.to_string(),
                stage: stage.name.clone(),
                checkpoint,
                text_layers: field(|c| c.text_layers),
                pano_layers: field(|c| c.pano_layers),
                cross_layers: field(|c| c.cross_layers),
                hidden: field(|c| c.hidden),
                heads: field(|c| c.heads),
                params_m: p.cost(model, "params_m"),
                gflops: p.cost(model, "gflops"),
                fps: p.cost(model, "fps"),
                val_seen: p.scores("val_seen", at),
                val_unseen: p.scores("val_unseen", at),
            }));
        }
        Ok(None)
    }

    /// `model`'s validation and cost points in `stage`, read by exact key.
    async fn points(&self, stage: &Stage, model: &str) -> StoreResult<Points> {
        // S1 trains one model and names its points without the model.
        let named = (stage.kind != StageKind::S1).then(|| model.to_string());
        let mut keys: Vec<String> = SPLITS
            .iter()
            .flat_map(|split| {
                VALIDATION_METRICS.iter().filter_map(|metric| {
                    MetricKey::validation(named.as_deref(), split, metric).map(|k| k.to_string())
                })
            })
            .collect();
        keys.extend(
            COSTS
                .iter()
                .filter_map(|c| MetricKey::cost(model, c).map(|k| k.to_string())),
        );
        let series = series_by_key(self.stage_points(source(stage), &keys, None).await?);
        Ok(Points {
            model: named,
            series,
        })
    }
}
