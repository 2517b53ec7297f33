//! The paper's ablation tables from finished chains (`icod compare`, the dashboard's compare
//! page): both read the chains' stored reports and lay out what this module computes.
//!
//! Each chain contributes its student — the last model of its chain — as the server's report
//! has it (the validation of the checkpoint the chain hands on). Chains whose specs differ only
//! in names, tags and stage seeds are one configuration: their rows are averaged, with the
//! sample standard deviation, over its distinct runs — chains that differ in names and tags
//! alone ran the same seeds and so the same numbers (a stage-cache hit, typically), and count
//! once. A configuration lands in a table when its `[kd]` differs from the
//! paper's defaults only in what that table varies:
//!
//! - **Table 4** (tab:MAKD_ablation): the abilities, row #1–#11 by the paper's ticks;
//! - **weighting** (Fig. fig_mkrw): `weighting`;
//! - **β** (Fig. fig_mktd_beta): `beta`;
//! - **KD kind** (Fig. fig_kd_type): `kinds` (with the abilities they need: logits feed only
//!   the decision ability).
//!
//! The default configuration is a row of every table (Table 4 #1, MKRW, β = 0.7, all kinds).

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::kd::{Ability, KdConfig, KindSwitches};
use crate::spec::ChainSpec;
use crate::status::ChainStatus;
use crate::views::{ChainWithReport, Scores};

/// MAGIC's Table 4 rows #1–#11: the abilities (T, V, L, G, B) each transfers.
pub const TABLE4: [[bool; 5]; 11] = [
    [true, true, true, true, true],
    [false, true, true, true, true],
    [true, false, true, true, true],
    [true, true, false, true, true],
    [true, true, true, false, true],
    [true, true, true, true, false],
    [true, false, false, false, false],
    [false, true, false, false, false],
    [false, false, true, true, false],
    [false, false, false, false, true],
    [false, false, false, false, false],
];

/// A metric's mean and sample standard deviation over a configuration's chains (`sd` is
/// absent for one chain).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    pub mean: f64,
    pub sd: Option<f64>,
}

impl Stat {
    fn of(values: &[f64]) -> Option<Stat> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let sd = (n > 1).then(|| {
            let ss: f64 = values.iter().map(|v| (v - mean).powi(2)).sum();
            (ss / (n - 1) as f64).sqrt()
        });
        Some(Stat { mean, sd })
    }
}

/// The metrics a row reports, per validation split.
/// A metric's name and how to read it from a summary.
type Metric = (&'static str, fn(&Scores) -> f64);

const METRICS: [Metric; 4] = [
    ("sr", |s| s.sr),
    ("spl", |s| s.spl),
    ("ndtw", |s| s.ndtw),
    ("sdtw", |s| s.sdtw),
];
const SPLITS: [&str; 2] = ["val_seen", "val_unseen"];

/// One configuration's row of a table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// What the table varies, for this row (e.g. `#9`, `equal`, `0.3`, `feat`).
    pub label: String,
    /// The configuration's chains, by name and id.
    pub chains: Vec<(String, String)>,
    /// How many distinct runs they are (chains differing only in name and tags are one run):
    /// what the statistics are over.
    pub runs: usize,
    /// `split → metric → stat`, over the distinct runs that reported that split.
    pub metrics: BTreeMap<String, BTreeMap<String, Stat>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Table {
    /// `table4`, `weighting`, `beta` or `kd-kind`.
    pub table: String,
    pub rows: Vec<Row>,
}

/// A finished chain's student: its spec and the report row of its last model.
pub struct StudentResult {
    pub id: String,
    pub spec: ChainSpec,
    pub seen: Option<Scores>,
    pub unseen: Option<Scores>,
}

impl StudentResult {
    /// The student's scores in a finished chain's report; `None` when the chain has not
    /// succeeded or its last model has no row yet.
    pub fn of(chain: &ChainWithReport) -> Result<Option<Self>, serde_json::Error> {
        if chain.detail.chain.status != ChainStatus::Succeeded {
            return Ok(None);
        }
        let spec: ChainSpec = serde_json::from_value(chain.detail.spec.clone())?;
        let Some(student) = spec.chain.last() else {
            return Ok(None);
        };
        let Some(row) = chain.report.models.iter().find(|m| &m.model == student) else {
            return Ok(None);
        };
        Ok(Some(StudentResult {
            id: chain.detail.chain.id.clone(),
            seen: row.val_seen,
            unseen: row.val_unseen,
            spec,
        }))
    }
}

/// The spec as a run: without what does not change its result (name, tags).
fn run(spec: &ChainSpec) -> ChainSpec {
    let mut spec = spec.clone();
    spec.name = String::new();
    spec.tags.clear();
    spec
}

/// The spec as a configuration: a [`run`] without its stage seeds, so chains of several seeds
/// group.
fn configuration(spec: &ChainSpec) -> Result<String, serde_json::Error> {
    let mut spec = run(spec);
    for s in [&mut spec.s1, &mut spec.s2, &mut spec.s3] {
        s.seed = 0;
    }
    if let Some(s4) = &mut spec.s4 {
        s4.seed = 0;
    }
    serde_json::to_string(&spec)
}

/// Which tables a `[kd]` is a row of, and its label there.
fn placements(kd: &KdConfig) -> Vec<(&'static str, String)> {
    let base = KdConfig::default();
    let mut out = Vec::new();
    let switches = Ability::ALL.map(|a| kd.abilities.get(a));
    let mut rest = kd.clone();
    rest.abilities = base.abilities;
    if rest == base {
        if let Some(i) = TABLE4.iter().position(|row| *row == switches) {
            out.push(("table4", format!("#{}", i + 1)));
        }
    }
    let mut rest = kd.clone();
    rest.weighting = base.weighting;
    if rest == base {
        let name = serde_json::to_value(kd.weighting)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default();
        out.push(("weighting", name));
    }
    let mut rest = kd.clone();
    rest.beta = base.beta;
    if rest == base {
        out.push(("beta", format!("{}", kd.beta)));
    }
    // KD kind: the kinds, with the abilities they need (logits feed only the decision).
    rest = kd.clone();
    rest.kinds = base.kinds;
    rest.abilities = base.abilities;
    if rest == base {
        let encoders = &switches[..4];
        let (all_encoders, no_encoder) = (
            encoders.iter().all(|&on| on),
            encoders.iter().all(|&on| !on),
        );
        let decision = kd.abilities.decision;
        let KindSwitches { attn, feat, logits } = kd.kinds;
        let label = match (attn, feat, logits) {
            (true, true, true) if all_encoders && decision => Some("all"),
            (false, true, false) if all_encoders && !decision => Some("feat"),
            (true, false, false) if all_encoders && !decision => Some("attn"),
            (false, false, true) if no_encoder && decision => Some("logits"),
            _ => None,
        };
        if let Some(label) = label {
            out.push(("kd-kind", label.to_string()));
        }
    }
    out
}

/// The tables of `results`, in the order table4, weighting, beta, kd-kind; rows in each table
/// in the paper's order (Table 4 by row number, β ascending, the others by label).
pub fn tables(results: &[StudentResult]) -> Result<Vec<Table>, serde_json::Error> {
    // Configuration → its chains, first seen first.
    let mut groups: Vec<(String, Vec<&StudentResult>)> = Vec::new();
    for r in results {
        let key = configuration(&r.spec)?;
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, members)) => members.push(r),
            None => groups.push((key, vec![r])),
        }
    }
    let mut tables: BTreeMap<&str, Vec<Row>> = BTreeMap::new();
    for (_, members) in &groups {
        for (table, label) in placements(&members[0].spec.kd) {
            tables.entry(table).or_default().push(row(&label, members)?);
        }
    }
    let mut out = Vec::new();
    for name in ["table4", "weighting", "beta", "kd-kind"] {
        let Some(mut rows) = tables.remove(name) else {
            continue;
        };
        match name {
            "table4" => rows.sort_by_key(|r| r.label[1..].parse::<usize>().unwrap_or(0)),
            "beta" => rows.sort_by(|a, b| {
                let v = |r: &Row| r.label.parse::<f64>().unwrap_or(0.0);
                v(a).total_cmp(&v(b))
            }),
            _ => rows.sort_by(|a, b| a.label.cmp(&b.label)),
        }
        out.push(Table {
            table: name.to_string(),
            rows,
        });
    }
    Ok(out)
}

fn row(label: &str, members: &[&StudentResult]) -> Result<Row, serde_json::Error> {
    // One member per distinct run, first seen first.
    let mut runs: Vec<(String, &StudentResult)> = Vec::new();
    for m in members {
        let key = serde_json::to_string(&run(&m.spec))?;
        if !runs.iter().any(|(k, _)| *k == key) {
            runs.push((key, m));
        }
    }
    let mut metrics = BTreeMap::new();
    for split in SPLITS {
        let scores: Vec<&Scores> = runs
            .iter()
            .map(|(_, m)| m)
            .filter_map(|m| match split {
                "val_seen" => m.seen.as_ref(),
                _ => m.unseen.as_ref(),
            })
            .collect();
        let mut of_split = BTreeMap::new();
        for (name, get) in METRICS {
            let values: Vec<f64> = scores.iter().map(|s| get(s)).collect();
            if let Some(stat) = Stat::of(&values) {
                of_split.insert(name.to_string(), stat);
            }
        }
        if !of_split.is_empty() {
            metrics.insert(split.to_string(), of_split);
        }
    }
    Ok(Row {
        label: label.to_string(),
        chains: members
            .iter()
            .map(|m| (m.spec.name.clone(), m.id.clone()))
            .collect(),
        runs: runs.len(),
        metrics,
    })
}

/// A table's heading.
pub fn title(table: &str) -> &'static str {
    match table {
        "table4" => "Table 4: meta-abilities transferred (T V L G B)",
        "weighting" => "Weighting of the meta-knowledge losses",
        "beta" => "MKTD β",
        _ => "Kinds of meta-knowledge",
    }
}

/// A row's label as the paper shows it (Table 4 with its ticks).
pub fn shown(table: &str, label: &str) -> String {
    if table != "table4" {
        return label.to_string();
    }
    let ticks = label[1..]
        .parse::<usize>()
        .ok()
        .and_then(|i| TABLE4.get(i.wrapping_sub(1)))
        .map(|row| {
            row.iter()
                .zip(["T", "V", "L", "G", "B"])
                .map(|(&on, l)| if on { l } else { "·" })
                .collect::<Vec<_>>()
                .join(" ")
        })
        .unwrap_or_default();
    format!("{label} {ticks}")
}

fn pct(stat: Option<&Stat>) -> String {
    match stat {
        None => "–".to_string(),
        Some(Stat { mean, sd: None }) => format!("{:.1}", mean * 100.0),
        Some(Stat { mean, sd: Some(sd) }) => format!("{:.1} ± {:.1}", mean * 100.0, sd * 100.0),
    }
}

/// The tables as Markdown: per row the student's SR, SPL, nDTW and sDTW in % on both
/// validation splits, mean ± sd over the configuration's distinct runs.
pub fn markdown(tables: &[Table]) -> String {
    let mut md = String::new();
    if tables.is_empty() {
        md.push_str("No finished chain is a row of a table.\n");
    }
    for t in tables {
        let _ = writeln!(md, "## {}\n", title(&t.table));
        let _ = writeln!(
            md,
            "| row | runs | seen SR | seen SPL | seen nDTW | seen sDTW | unseen SR | \
             unseen SPL | unseen nDTW | unseen sDTW |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
        for r in &t.rows {
            let get = |split: &str, m: &str| pct(r.metrics.get(split).and_then(|s| s.get(m)));
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                shown(&t.table, &r.label),
                r.runs,
                get("val_seen", "sr"),
                get("val_seen", "spl"),
                get("val_seen", "ndtw"),
                get("val_seen", "sdtw"),
                get("val_unseen", "sr"),
                get("val_unseen", "spl"),
                get("val_unseen", "ndtw"),
                get("val_unseen", "sdtw"),
            );
        }
        md.push('\n');
    }
    md
}

/// One line per table, row, split and metric: `table,row,runs,split,metric,mean,sd` (rates
/// as fractions; `sd` empty for one run).
pub fn csv(tables: &[Table]) -> String {
    let mut out = String::from("table,row,runs,split,metric,mean,sd\n");
    for t in tables {
        for r in &t.rows {
            for (split, metrics) in &r.metrics {
                for (metric, stat) in metrics {
                    let sd = stat.sd.map_or(String::new(), |sd| sd.to_string());
                    let _ = writeln!(
                        out,
                        "{},{},{},{split},{metric},{},{sd}",
                        t.table, r.label, r.runs, stat.mean
                    );
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kd(edit: impl FnOnce(&mut KdConfig)) -> KdConfig {
        let mut kd = KdConfig::default();
        edit(&mut kd);
        kd
    }

    #[test]
    fn each_kd_lands_in_the_tables_it_varies() {
        let all = placements(&KdConfig::default());
        assert_eq!(
            all,
            [
                ("table4", "#1".to_string()),
                ("weighting", "mkrw".to_string()),
                ("beta", "0.7".to_string()),
                ("kd-kind", "all".to_string()),
            ]
        );
        let local_global = kd(|k| {
            k.abilities.text = false;
            k.abilities.visual = false;
            k.abilities.decision = false;
        });
        assert_eq!(placements(&local_global), [("table4", "#9".to_string())]);
        let equal = kd(|k| k.weighting = crate::kd::Weighting::Equal);
        assert_eq!(placements(&equal), [("weighting", "equal".to_string())]);
        assert_eq!(
            placements(&kd(|k| k.beta = 0.3)),
            [("beta", "0.3".to_string())]
        );
        let feat = kd(|k| {
            k.kinds.attn = false;
            k.kinds.logits = false;
            k.abilities.decision = false;
        });
        assert_eq!(placements(&feat), [("kd-kind", "feat".to_string())]);
        let logits = kd(|k| {
            (k.abilities.text, k.abilities.visual) = (false, false);
            (k.abilities.local, k.abilities.global) = (false, false);
            (k.kinds.attn, k.kinds.feat) = (false, false);
        });
        assert_eq!(
            placements(&logits),
            [("kd-kind", "logits".to_string())],
            "(abilities #10 with other kinds is no Table 4 row)"
        );
        assert!(
            placements(&kd(|k| k.alpha = 0.3)).is_empty(),
            "no table varies α"
        );
    }

    /// Two chains that differ in name and tags alone ran the same seeds (a stage-cache hit):
    /// one run, whose numbers count once; another seed is a second run.
    #[test]
    fn chains_of_one_run_count_once() {
        let spec = ChainSpec::from_toml(
            "name = \"a\"\nchain = [\"L\"]\n[dataset.synthetic]\nseed = 1\n\
             [models.L]\npreset = \"tiny-l\"\n",
        )
        .unwrap();
        let result = |name: &str, tag: &str, seed: u64, sr: f64| {
            let mut spec = spec.clone();
            spec.name = name.to_string();
            spec.tags = vec![tag.to_string()];
            spec.s1.seed = seed;
            let scores = Scores {
                sr,
                spl: sr,
                ne: 0.0,
                osr: sr,
                tl: 0.0,
                ndtw: sr,
                sdtw: sr,
            };
            StudentResult {
                id: name.to_string(),
                spec,
                seen: Some(scores),
                unseen: Some(scores),
            }
        };
        let same = [result("a", "x", 1, 0.5), result("b", "y", 1, 0.5)];
        let t = tables(&same).unwrap();
        let row = &t[0].rows[0];
        assert_eq!((row.chains.len(), row.runs), (2, 1));
        assert_eq!(
            row.metrics["val_unseen"]["sr"].sd, None,
            "one run has no sd"
        );
        let seeds = [
            result("a", "x", 1, 0.5),
            result("b", "y", 1, 0.5),
            result("c", "x", 2, 0.25),
        ];
        let row = &tables(&seeds).unwrap()[0].rows[0];
        assert_eq!((row.chains.len(), row.runs), (3, 2));
        let sr = row.metrics["val_unseen"]["sr"];
        assert!(
            (sr.mean - 0.375).abs() < 1e-12,
            "(0.5 + 0.25) / 2, not (0.5 + 0.5 + 0.25) / 3"
        );
    }

    #[test]
    fn stats_are_the_mean_and_the_sample_sd() {
        assert_eq!(Stat::of(&[]), None);
        assert_eq!(
            Stat::of(&[0.5]),
            Some(Stat {
                mean: 0.5,
                sd: None
            })
        );
        let s = Stat::of(&[0.25, 0.5, 0.75]).unwrap();
        assert!((s.mean - 0.5).abs() < 1e-12);
        assert!(
            (s.sd.unwrap() - 0.25).abs() < 1e-12,
            "√((1/16 + 0 + 1/16) / 2)"
        );
    }
}
