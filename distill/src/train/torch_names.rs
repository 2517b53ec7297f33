//! icod's variables under the module names of VLN-DUET's `GlocalTextPathNavCMT` (which GOAT
//! extends): the map that reads a PyTorch teacher into icod (`models.X.init`) and writes an icod
//! model for the authors' code (`icod export --to pytorch`), issue 18.
//!
//! Where DUET has a module doing what icod's does, its names are DUET's: the text encoder's
//! BertLayers (`lang_encoder.layer.*`), the panorama encoder's `nn.TransformerEncoderLayer`s
//! (one fused `in_proj` for query, key and value), the cross-modal GraphLXRTXLayers
//! (`visual_attention`, `visn_self_att`, `visn_inter`, `visn_output`) and the `ClsPrediction`
//! heads (`net.0`, `net.2`, `net.3`). icod's own additions — the \[STOP\]/\[MEM\] token types,
//! the view and node projections, the per-head distance slope, the panorama's attention pooling
//! — sit in the same modules under names of their own (`local_encoder.view_linear`, …), so a
//! real DUET checkpoint maps its shared modules and leaves those to the seed
//! (`init_strict = false` lists them). Key biases have no icod variable: a bias on every key
//! adds the same q·b to each of a query's scores, which softmax cancels, so dropping them is
//! exact (reading) and zeros restore them (writing).
//!
//! `tests/fixtures/make_torch_teacher.py` writes a teacher under these names and computes a
//! decision step in PyTorch; a test loads it here and gets the same logits.

use std::collections::HashMap;

use candle::Tensor;

/// How the modules inside a renamed prefix name their parts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Inner {
    /// The same names on both sides (BertLayer, embeddings, heads after their prefix).
    Same,
    /// GraphLXRTXLayer → icod's cross layer.
    Cross,
    /// `nn.TransformerEncoderLayer` → icod's self-attention layer.
    Transformer,
}

/// DUET prefix → icod prefix, and how the parts below it are named. First match wins.
const PREFIXES: &[(&str, &str, Inner)] = &[
    (
        "embeddings.word_embeddings.",
        "text.embeddings.word_embeddings.",
        Inner::Same,
    ),
    (
        "embeddings.position_embeddings.",
        "text.embeddings.position_embeddings.",
        Inner::Same,
    ),
    (
        "embeddings.LayerNorm.",
        "text.embeddings.LayerNorm.",
        Inner::Same,
    ),
    ("lang_encoder.layer.", "text.encoder.layer.", Inner::Same),
    (
        "img_embeddings.img_linear.",
        "visual.embeddings.img_linear.",
        Inner::Same,
    ),
    (
        "img_embeddings.img_layer_norm.",
        "visual.embeddings.img_LayerNorm.",
        Inner::Same,
    ),
    (
        "img_embeddings.loc_linear.",
        "visual.embeddings.ang_linear.",
        Inner::Same,
    ),
    (
        "img_embeddings.loc_layer_norm.",
        "visual.embeddings.ang_LayerNorm.",
        Inner::Same,
    ),
    (
        "img_embeddings.layer_norm.",
        "visual.embeddings.LayerNorm.",
        Inner::Same,
    ),
    (
        "img_embeddings.pano_encoder.layers.",
        "visual.encoder.layer.",
        Inner::Transformer,
    ),
    ("img_embeddings.gaa.", "visual.gaa.", Inner::Same),
    (
        "local_encoder.encoder.x_layers.",
        "local.encoder.layer.",
        Inner::Cross,
    ),
    (
        "local_encoder.view_linear.",
        "local.embeddings.view_linear.",
        Inner::Same,
    ),
    (
        "local_encoder.ang_linear.",
        "local.embeddings.ang_linear.",
        Inner::Same,
    ),
    (
        "local_encoder.token_type_embeddings.",
        "local.embeddings.token_type_embeddings.",
        Inner::Same,
    ),
    (
        "local_encoder.layer_norm.",
        "local.embeddings.LayerNorm.",
        Inner::Same,
    ),
    (
        "global_encoder.encoder.x_layers.",
        "global.encoder.layer.",
        Inner::Cross,
    ),
    (
        "global_encoder.node_linear.",
        "global.embeddings.node_linear.",
        Inner::Same,
    ),
    (
        "global_encoder.gmap_step_embeddings.",
        "global.embeddings.step_embeddings.",
        Inner::Same,
    ),
    (
        "global_encoder.token_type_embeddings.",
        "global.embeddings.token_type_embeddings.",
        Inner::Same,
    ),
    (
        "global_encoder.layer_norm.",
        "global.embeddings.LayerNorm.",
        Inner::Same,
    ),
    // N.B. DUET's `sprel_linear` is one slope for all heads ([1, 1] and a bias); icod learns
    // one per head, so it is a name of its own and DUET's stays unused.
    (
        "global_encoder.sprel_heads.",
        "global.dist_bias.",
        Inner::Same,
    ),
    ("local_sap_head.net.0.", "local.head.dense.", Inner::Same),
    (
        "local_sap_head.net.2.",
        "local.head.LayerNorm.",
        Inner::Same,
    ),
    ("local_sap_head.net.3.", "local.head.out.", Inner::Same),
    ("global_sap_head.net.0.", "global.head.dense.", Inner::Same),
    (
        "global_sap_head.net.2.",
        "global.head.LayerNorm.",
        Inner::Same,
    ),
    ("global_sap_head.net.3.", "global.head.out.", Inner::Same),
    (
        "sap_fuse_linear.net.0.",
        "decision.fuse.dense.",
        Inner::Same,
    ),
    (
        "sap_fuse_linear.net.2.",
        "decision.fuse.LayerNorm.",
        Inner::Same,
    ),
    ("sap_fuse_linear.net.3.", "decision.fuse.out.", Inner::Same),
];

/// Inside a cross-modal layer (after `{i}.`): GraphLXRTXLayer part → icod part.
const CROSS_PARTS: &[(&str, &str)] = &[
    ("visual_attention.att.", "cross_attention.self."),
    ("visual_attention.output.", "cross_attention.output."),
    ("visn_self_att.", "attention."),
    ("visn_inter.", "intermediate."),
    ("visn_output.", "output."),
];

/// Inside a panorama layer (after `{i}.`): `nn.TransformerEncoderLayer` part → icod part. The
/// fused `self_attn.in_proj_{weight,bias}` are split by [`to_icod`].
const TRANSFORMER_PARTS: &[(&str, &str)] = &[
    ("self_attn.out_proj.", "attention.output.dense."),
    ("norm1.", "attention.output.LayerNorm."),
    ("linear1.", "intermediate.dense."),
    ("linear2.", "output.dense."),
    ("norm2.", "output.LayerNorm."),
];

/// Prefixes wrappers put before the model's own names: DUET's `VLNBert` (`vln_bert.`) and
/// `nn.DataParallel` (`module.`).
const WRAPPERS: &[&str] = &["module.", "vln_bert."];

fn parts(inner: Inner) -> &'static [(&'static str, &'static str)] {
    match inner {
        Inner::Same => &[],
        Inner::Cross => CROSS_PARTS,
        Inner::Transformer => TRANSFORMER_PARTS,
    }
}

/// `rest` = `{layer}.{part}…`: the part renamed by `table` (`from` → `to` or back).
fn rename_part(rest: &str, table: &[(&str, &str)], forward: bool) -> Option<String> {
    if table.is_empty() {
        return Some(rest.to_string());
    }
    let (layer, part) = rest.split_once('.')?;
    table.iter().find_map(|&(duet, icod)| {
        let (from, to) = if forward { (duet, icod) } else { (icod, duet) };
        part.strip_prefix(from)
            .map(|tail| format!("{layer}.{to}{tail}"))
    })
}

/// A DUET name without its wrappers' prefixes.
fn unwrap(name: &str) -> &str {
    let mut name = name;
    while let Some(inner) = WRAPPERS.iter().find_map(|w| name.strip_prefix(w)) {
        name = inner;
    }
    name
}

/// A state_dict under icod's names.
#[derive(Debug, Default)]
pub struct Mapped {
    pub tensors: HashMap<String, Tensor>,
    /// The name each tensor had in the file, for the load's report.
    pub origin: HashMap<String, String>,
    /// Names of the file that map to nothing.
    pub unmapped: Vec<String>,
}

/// The state_dict's tensors under icod's names; a fused panorama `in_proj` becomes the query,
/// key and value it holds (the key bias dropped: it cancels).
pub fn to_icod(tensors: Vec<(String, Tensor)>) -> candle::Result<Mapped> {
    let mut out = Mapped::default();
    let put = |out: &mut Mapped, name: String, t: Tensor, original: &str| {
        out.origin.insert(name.clone(), original.to_string());
        out.tensors.insert(name, t);
    };
    for (original, t) in tensors {
        let name = unwrap(&original);
        let mapped = PREFIXES.iter().find_map(|&(duet, icod, inner)| {
            let rest = name.strip_prefix(duet)?;
            Some((icod, inner, rest))
        });
        let Some((icod, inner, rest)) = mapped else {
            out.unmapped.push(original);
            continue;
        };
        if inner == Inner::Transformer {
            if let Some((layer, kind)) = rest.split_once(".self_attn.in_proj_") {
                if !matches!(kind, "weight" | "bias") {
                    out.unmapped.push(original);
                    continue;
                }
                let base = format!("{icod}{layer}.attention.self.");
                for (part, chunk) in ["query", "key", "value"].iter().zip(t.chunk(3, 0)?) {
                    if !(kind == "bias" && *part == "key") {
                        put(
                            &mut out,
                            format!("{base}{part}.{kind}"),
                            chunk.contiguous()?,
                            &original,
                        );
                    }
                }
                continue;
            }
        }
        match rename_part(rest, parts(inner), true) {
            Some(rest) => put(&mut out, format!("{icod}{rest}"), t, &original),
            None => out.unmapped.push(original),
        }
    }
    Ok(out)
}

/// An icod model's variables under DUET's names (no wrapper prefix), for the authors' code:
/// the panorama's query, key and value fused into `in_proj`, and zero key biases where DUET's
/// layers have them (they cancel in softmax). Variables with no DUET name are an error naming
/// them: the map covers every variable of the architecture.
pub fn from_icod(vars: &[(String, Tensor)]) -> Result<Vec<(String, Tensor)>, String> {
    let by_name: HashMap<&str, &Tensor> = vars.iter().map(|(k, t)| (k.as_str(), t)).collect();
    let mut out = Vec::new();
    for (name, t) in vars {
        let (duet, icod, inner) = PREFIXES
            .iter()
            .find(|(_, icod, _)| name.starts_with(icod))
            .ok_or_else(|| format!("{name} has no DUET name"))?;
        let rest = &name[icod.len()..];
        if *inner == Inner::Transformer && rest.contains(".attention.self.") {
            // Written once, fused, from the query's weight or bias.
            let (layer, part) = rest.split_once(".attention.self.").expect("checked");
            let Some(kind) = part.strip_prefix("query.") else {
                continue;
            };
            let get = |p: &str| {
                by_name
                    .get(format!("{icod}{layer}.attention.self.{p}.{kind}").as_str())
                    .map(|t| (*t).clone())
            };
            let q = get("query").expect("this is the query");
            let k = get("key")
                .map_or_else(|| q.zeros_like(), Ok)
                .map_err(|e| e.to_string())?;
            let v = get("value").ok_or_else(|| format!("{name}: no value beside the query"))?;
            let fused = Tensor::cat(&[&q, &k, &v], 0).map_err(|e| e.to_string())?;
            out.push((format!("{duet}{layer}.self_attn.in_proj_{kind}"), fused));
            continue;
        }
        let rest = rename_part(rest, parts(*inner), false)
            .ok_or_else(|| format!("{name} has no DUET name"))?;
        let duet_name = format!("{duet}{rest}");
        // DUET's attention keys have a bias; icod's (cancelling) do not.
        if let Some(stem) = duet_name.strip_suffix(".key.weight") {
            let zeros = Tensor::zeros(t.dim(0).map_err(|e| e.to_string())?, t.dtype(), t.device())
                .map_err(|e| e.to_string())?;
            out.push((format!("{stem}.key.bias"), zeros));
        }
        out.push((duet_name, t.clone()));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}
