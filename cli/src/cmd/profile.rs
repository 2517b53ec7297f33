//! `icod profile SPEC`: size and cost of every model of a chain, in the paper's measuring
//! setting (one decision step at batch 8, instruction length 44, 3 candidates, 6 visited nodes).

use std::path::{Path, PathBuf};

use clap::Args;
use icod_api::agent::AgentConfig;
use icod_api::spec::{ChainSpec, DatasetSpec};
use icod_distill::model::{flops_per_step, PAPER_SETTING};
use serde::Serialize;

use super::common::{cache_dir, read_spec};

#[derive(Debug, Args)]
pub struct ProfileArgs {
    /// The chain spec (TOML).
    spec: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
pub struct ModelProfile {
    pub model: String,
    pub text_layers: usize,
    pub pano_layers: usize,
    pub cross_layers: usize,
    pub hidden: usize,
    pub heads: usize,
    pub params_m: f64,
    pub gflops: f64,
    /// Of `gflops`, the text encoder's share (run once per episode in a rollout).
    pub text_gflops: f64,
    pub params_vs_first: f64,
    pub gflops_vs_first: f64,
}

/// The resolved configs of a chain's models: vocabulary and feature width from the dataset
/// when it can be opened here (synthetic ones are generated), else the presets' own.
pub fn chain_configs(spec: &ChainSpec) -> anyhow::Result<Vec<(String, AgentConfig)>> {
    let dims = match &spec.dataset {
        DatasetSpec::Synthetic(_) => {
            let ds = icod_distill::train::data::open_dataset(
                &spec.dataset,
                &cache_dir()?,
                Path::new("."),
            )?;
            Some((ds.vocab_size(), ds.features().map(|f| f.dim())))
        }
        DatasetSpec::R2r(_) => None,
    };
    spec.chain
        .iter()
        .map(|name| {
            let cfg = spec.model_config(name, dims.map(|d| d.0), dims.and_then(|d| d.1))?;
            Ok((name.clone(), cfg))
        })
        .collect()
}

pub fn profiles(spec: &ChainSpec) -> anyhow::Result<Vec<ModelProfile>> {
    let mut out: Vec<ModelProfile> = Vec::new();
    for (name, cfg) in chain_configs(spec)? {
        let flops = flops_per_step(&cfg, PAPER_SETTING);
        let params_m = cfg.param_count() as f64 / 1e6;
        let gflops = flops.total() as f64 / 1e9;
        let (p0, g0) = out
            .first()
            .map_or((params_m, gflops), |f| (f.params_m, f.gflops));
        out.push(ModelProfile {
            model: name,
            text_layers: cfg.text_layers,
            pano_layers: cfg.pano_layers,
            cross_layers: cfg.cross_layers,
            hidden: cfg.hidden,
            heads: cfg.heads,
            params_m,
            gflops,
            text_gflops: flops.text as f64 / 1e9,
            params_vs_first: params_m / p0,
            gflops_vs_first: gflops / g0,
        });
    }
    Ok(out)
}

pub fn run(args: ProfileArgs) -> anyhow::Result<()> {
    let spec = read_spec(&args.spec)?;
    let rows = profiles(&spec)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "one decision step at batch {}, instruction length {}, {} candidates, {} visited nodes",
        PAPER_SETTING.batch, PAPER_SETTING.text_len, PAPER_SETTING.cands, PAPER_SETTING.visited
    );
    println!(
        "{:<8} {:>10} {:>7} {:>6} {:>11} {:>8} {:>9} {:>8}",
        "model", "layers", "hidden", "heads", "params (M)", "ratio", "GFLOPs", "ratio"
    );
    for r in &rows {
        println!(
            "{:<8} {:>10} {:>7} {:>6} {:>11.2} {:>8.3} {:>9.3} {:>8.3}",
            r.model,
            format!("{}/{}/{}", r.text_layers, r.pano_layers, r.cross_layers),
            r.hidden,
            r.heads,
            r.params_m,
            r.params_vs_first,
            r.gflops,
            r.gflops_vs_first
        );
    }
    Ok(())
}
