//! `icod compare`: the paper's ablation tables ([`icod_api::compare`]) from chains stored on a
//! server, picked by id or by tag, as Markdown, JSON or CSV.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use icod_api::compare::{csv, markdown, tables, StudentResult};

use super::common::{block_on, ServerOpts};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Format {
    Md,
    Json,
    Csv,
}

#[derive(Debug, Args)]
pub struct CompareArgs {
    /// Chains by id (added to those of `--tag`).
    ids: Vec<String>,
    /// Every chain submitted with this tag (`icod submit --tag`).
    #[arg(long)]
    tag: Option<String>,
    #[arg(long, value_enum, default_value = "md")]
    format: Format,
    /// Write the output here instead of standard output.
    #[arg(short, long)]
    output: Option<PathBuf>,
    #[command(flatten)]
    server: ServerOpts,
}

pub fn run(args: CompareArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    let results = block_on(async {
        let mut ids = args.ids.clone();
        if let Some(tag) = &args.tag {
            ids.extend(
                client
                    .all_chains(Some(tag))
                    .await?
                    .into_iter()
                    .map(|c| c.id),
            );
        }
        anyhow::ensure!(
            !ids.is_empty(),
            "no chain to compare: name chains by id or give a --tag that some chain carries"
        );
        let mut results = Vec::new();
        for id in &ids {
            let chain = client.chain_report(id).await?;
            match StudentResult::of(&chain)
                .with_context(|| format!("chain {id}: its stored spec"))?
            {
                Some(r) => results.push(r),
                None => eprintln!(
                    "chain {id} ({}) is {}: left out",
                    chain.detail.chain.name, chain.detail.chain.status
                ),
            }
        }
        Ok(results)
    })?;
    let tables = tables(&results)?;
    let text = match args.format {
        Format::Md => markdown(&tables),
        Format::Json => serde_json::to_string_pretty(&tables)? + "\n",
        Format::Csv => csv(&tables),
    };
    match &args.output {
        Some(path) => {
            std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?
        }
        None => print!("{text}"),
    }
    Ok(())
}
