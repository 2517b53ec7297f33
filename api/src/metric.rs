//! Metric keys: how a stage names what it reports, one type for the trainers that write the
//! keys and the server, the CLI and the dashboard that read them (issue 16).
//!
//! A key is `[{model}/]{name}`: S1 trains one model and leaves the model out; S2–S4 name it.
//! Two families have a fixed shape that readers look for:
//! - validation: `{split}/{metric}`, e.g. `B/val_unseen/sr`;
//! - costs a worker measured of a finished model: `{model}/params_m`, `…/gflops`, `…/fps`.
//!
//! Every other name (`loss`, `lr`, `kd/text`, `lambda/local`, …) is a training series, read
//! only by people.

use std::fmt;
use std::str::FromStr;

/// The validation splits a stage reports, in this order.
pub const SPLITS: [&str; 2] = ["val_seen", "val_unseen"];
/// R2R's metrics (Sec. 5.1 of the paper), as validation reports them.
pub const VALIDATION_METRICS: [&str; 7] = ["sr", "spl", "ne", "osr", "tl", "ndtw", "sdtw"];
/// What a worker measures of each model a stage outputs.
pub const COSTS: [&str; 3] = ["params_m", "gflops", "fps"];

/// What a key measures.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum MetricName {
    /// `{split}/{metric}`, both from [`SPLITS`] and [`VALIDATION_METRICS`].
    Validation {
        split: &'static str,
        metric: &'static str,
    },
    /// One of [`COSTS`].
    Cost(&'static str),
    /// Anything else a trainer reports.
    Training(String),
}

/// A metric key: the model it is of (`None` for S1's one model) and what it measures.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct MetricKey {
    pub model: Option<String>,
    pub name: MetricName,
}

/// The dashboard chart a series is drawn in, decided here so the page does not parse keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub enum Chart {
    /// val_unseen's SR, SPL and nDTW.
    Validation,
    /// The loss and its parts (`loss`, `loss/…`, `ce`, the KD total `kd`).
    Loss,
    /// The per-ability KD losses (`kd/{ability}`).
    Kd,
    /// MKRW's ability weights (`lambda/{ability}`).
    Lambda,
    /// MKTD's trajectory weight.
    Gamma,
}

/// The chart of the series named `key`, if the dashboard draws it: by the key's last parts,
/// whatever model prefixes it.
pub fn chart_of(key: &str) -> Option<Chart> {
    if let Some((split, metric)) = key.parse::<MetricKey>().ok()?.as_validation() {
        return (split == "val_unseen" && ["sr", "spl", "ndtw"].contains(&metric))
            .then_some(Chart::Validation);
    }
    let parts: Vec<&str> = key.split('/').collect();
    let (last, inner) = parts.split_last()?;
    let has = |part: &str| inner.contains(&part);
    if has("lambda") {
        Some(Chart::Lambda)
    } else if has("kd") {
        Some(Chart::Kd)
    } else if *last == "gamma" {
        Some(Chart::Gamma)
    } else if ["loss", "ce", "kd"].contains(last) || has("loss") {
        Some(Chart::Loss)
    } else {
        None
    }
}

/// A key that is not well formed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MetricKeyError {
    #[error("metric key {0:?}: empty, or an empty part between slashes")]
    Empty(String),
    #[error("metric key {0:?}: a cost ({costs}) is always of a named model", costs = COSTS.join(", "))]
    CostWithoutModel(String),
}

fn known(list: &'static [&'static str], s: &str) -> Option<&'static str> {
    list.iter().copied().find(|x| *x == s)
}

impl MetricKey {
    /// `[{model}/]{split}/{metric}`; `None` when `split` or `metric` is not one of R2R's.
    pub fn validation(model: Option<&str>, split: &str, metric: &str) -> Option<Self> {
        Some(MetricKey {
            model: model.map(String::from),
            name: MetricName::Validation {
                split: known(&SPLITS, split)?,
                metric: known(&VALIDATION_METRICS, metric)?,
            },
        })
    }

    /// `{model}/{cost}`; `None` when `cost` is not one of [`COSTS`].
    pub fn cost(model: &str, cost: &str) -> Option<Self> {
        Some(MetricKey {
            model: Some(model.to_string()),
            name: MetricName::Cost(known(&COSTS, cost)?),
        })
    }

    /// `[{model}/]{name}`, a training series.
    pub fn training(model: Option<&str>, name: impl Into<String>) -> Self {
        MetricKey {
            model: model.map(String::from),
            name: MetricName::Training(name.into()),
        }
    }

    /// The split and metric of a validation key.
    pub fn as_validation(&self) -> Option<(&'static str, &'static str)> {
        match self.name {
            MetricName::Validation { split, metric } => Some((split, metric)),
            _ => None,
        }
    }
}

impl fmt::Display for MetricName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MetricName::Validation { split, metric } => write!(f, "{split}/{metric}"),
            MetricName::Cost(c) => f.write_str(c),
            MetricName::Training(n) => f.write_str(n),
        }
    }
}

impl fmt::Display for MetricKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(m) = &self.model {
            write!(f, "{m}/")?;
        }
        write!(f, "{}", self.name)
    }
}

impl FromStr for MetricKey {
    type Err = MetricKeyError;

    /// Reads the two fixed families from the right (`…/{split}/{metric}`, `{model}/{cost}`);
    /// any other key is a training series whose model, if any, only its stage knows, so it
    /// is kept whole with no model.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let parts: Vec<&str> = s.split('/').collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(MetricKeyError::Empty(s.to_string()));
        }
        if let [model @ .., split, metric] = parts.as_slice() {
            if let (Some(split), Some(metric)) =
                (known(&SPLITS, split), known(&VALIDATION_METRICS, metric))
            {
                if model.len() <= 1 {
                    return Ok(MetricKey {
                        model: model.first().map(|m| m.to_string()),
                        name: MetricName::Validation { split, metric },
                    });
                }
            }
        }
        match parts.as_slice() {
            [model, cost] if known(&COSTS, cost).is_some() => {
                Ok(MetricKey::cost(model, cost).expect("a known cost"))
            }
            [cost] if known(&COSTS, cost).is_some() => {
                Err(MetricKeyError::CostWithoutModel(s.to_string()))
            }
            _ => Ok(MetricKey::training(None, s)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fixed_families_round_trip_through_their_text() {
        let keys = [
            (
                "val_unseen/sr",
                MetricKey::validation(None, "val_unseen", "sr"),
            ),
            (
                "B/val_seen/ndtw",
                MetricKey::validation(Some("B"), "val_seen", "ndtw"),
            ),
            ("M/fps", MetricKey::cost("M", "fps")),
        ];
        for (text, key) in keys {
            let key = key.expect("well formed");
            assert_eq!(key.to_string(), text);
            assert_eq!(text.parse::<MetricKey>(), Ok(key));
        }
        let k: MetricKey = "S/val_unseen/spl".parse().unwrap();
        assert_eq!(k.model.as_deref(), Some("S"));
        assert_eq!(k.as_validation(), Some(("val_unseen", "spl")));
    }

    #[test]
    fn other_keys_are_training_series_kept_whole() {
        for text in ["loss", "loss/grounding", "B/kd/text", "lambda/local"] {
            let k: MetricKey = text.parse().unwrap();
            assert_eq!(k, MetricKey::training(None, text));
            assert_eq!(k.to_string(), text);
            assert_eq!(k.as_validation(), None);
        }
        assert_eq!(
            MetricKey::training(Some("B"), "kd/text").to_string(),
            "B/kd/text"
        );
        // Not R2R's split or metric: not a validation key.
        assert_eq!(MetricKey::validation(None, "test", "sr"), None);
        assert_eq!(MetricKey::validation(None, "val_unseen", "acc"), None);
        assert!(matches!(
            "x/a/val_unseen/sr".parse::<MetricKey>().unwrap().name,
            MetricName::Training(_)
        ));
    }

    #[test]
    fn every_series_the_runners_report_lands_in_its_chart() {
        let cases = [
            ("val_unseen/sr", Some(Chart::Validation)),
            ("B/val_unseen/ndtw", Some(Chart::Validation)),
            ("B/val_seen/sr", None),
            ("val_unseen/ne", None),
            ("loss", Some(Chart::Loss)),
            ("loss/grounding", Some(Chart::Loss)),
            ("B/loss", Some(Chart::Loss)),
            ("B/ce", Some(Chart::Loss)),
            ("B/kd", Some(Chart::Loss)),
            ("B/kd/visual", Some(Chart::Kd)),
            ("B/lambda/text", Some(Chart::Lambda)),
            ("B/gamma", Some(Chart::Gamma)),
            ("lr", None),
            ("B/fps", None),
            ("grounding/accuracy", None),
        ];
        for (key, chart) in cases {
            assert_eq!(chart_of(key), chart, "{key}");
        }
    }

    #[test]
    fn malformed_keys_say_why() {
        assert_eq!(
            "a//b".parse::<MetricKey>(),
            Err(MetricKeyError::Empty("a//b".into()))
        );
        assert_eq!(
            "fps".parse::<MetricKey>().unwrap_err().to_string(),
            "metric key \"fps\": a cost (params_m, gflops, fps) is always of a named model"
        );
    }
}
