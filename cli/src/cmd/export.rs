//! `icod export`: a trained model for the robot, in the authors' PyTorch code's terms (issue 18).

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use icod_distill::train::checkpoint::{
    load_model, sorted_vars, write_tensors, META_CONFIG, META_VOCAB,
};
use icod_distill::train::torch_names::from_icod;

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// An icod model checkpoint: a stage's best or last, or what `icod fetch` downloaded.
    checkpoint: PathBuf,
    /// What to write.
    #[arg(long = "to", value_enum)]
    to: ExportFormat,
    /// Where to write it.
    #[arg(short, long)]
    output: PathBuf,
    /// Put this before every name, e.g. `vln_bert.` for DUET's `VLNBert` wrapper.
    #[arg(long, default_value = "")]
    prefix: String,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ExportFormat {
    /// A state_dict under VLN-DUET's `GlocalTextPathNavCMT` module names, as safetensors
    /// (`safetensors.torch.load_file` reads it into a dict for `load_state_dict`).
    Pytorch,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let ExportFormat::Pytorch = args.to;
    let model = load_model(&args.checkpoint)?;
    let vars = sorted_vars(&model.varmap);
    let tensors: Vec<_> = from_icod(&vars)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.checkpoint.display()))?
        .into_iter()
        .map(|(k, t)| (format!("{}{k}", args.prefix), t))
        .collect();
    // The config rides along, so the file still says what architecture it holds.
    let mut metadata = HashMap::from([
        ("format".to_string(), "pt".to_string()),
        (
            "icod.names".to_string(),
            "VLN-DUET GlocalTextPathNavCMT".to_string(),
        ),
        (
            META_CONFIG.to_string(),
            serde_json::to_string(&model.config).expect("a config serialises"),
        ),
    ]);
    if let Some(vocab) = &model.vocab_json {
        metadata.insert(META_VOCAB.to_string(), vocab.clone());
    }
    write_tensors(&args.output, &tensors, metadata)
        .with_context(|| format!("writing {}", args.output.display()))?;
    eprintln!(
        "{}: {} tensors under VLN-DUET's names ({} icod variables)",
        args.output.display(),
        tensors.len(),
        vars.len()
    );
    Ok(())
}
