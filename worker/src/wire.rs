//! The server's replies as the client reads them. The lease protocol (grant, checkpoints,
//! heartbeat, outcome, metric points) is `icod_api::lease`, compiled by both sides; the rest are
//! still mirrors of `icod-server`'s types, kept here so a worker does not link the server;
//! unknown fields are ignored, so the server may add some.

pub use icod_api::lease::{Checkpoint, Grant, HeartbeatReply, Point, StageOutcome};
pub use icod_api::views::{
    Chain, ChainDetail, ChainPage, MetricsReply, Series, Stage, Worker as WorkerDetail,
};
use serde::{Deserialize, Serialize};

/// A registration's answer: the worker's id and the key it sends with every lease verb.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Worker {
    pub id: String,
    pub name: String,
    pub key: String,
}

/// `GET /api/v1/chains/{id}`: the chain and its report tables, which the server computes from
/// its records (server/src/store/report.rs).
#[derive(Debug, Clone, Deserialize)]
pub struct ChainWithReport {
    #[serde(flatten)]
    pub detail: ChainDetail,
    pub report: ReportTables,
}

#[derive(Debug, Clone, Default, Deserialize)]
pub struct ReportTables {
    pub models: Vec<ReportModel>,
    pub s3: Vec<ReportS3>,
}

/// One validation's scores (fractions, metres).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct Scores {
    pub sr: f64,
    pub spl: f64,
    pub ne: f64,
    pub osr: f64,
    pub tl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
}

/// A model's row: the checkpoint the chain hands on for it, its architecture, what its worker
/// measured, and the validation that checkpoint was picked by.
#[derive(Debug, Clone, Deserialize)]
pub struct ReportModel {
    pub model: String,
    pub stage: String,
    pub checkpoint: Checkpoint,
    pub text_layers: Option<usize>,
    pub pano_layers: Option<usize>,
    pub cross_layers: Option<usize>,
    pub hidden: Option<usize>,
    pub heads: Option<usize>,
    pub params_m: Option<f64>,
    pub gflops: Option<f64>,
    pub fps: Option<f64>,
    pub val_seen: Option<Scores>,
    pub val_unseen: Option<Scores>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ReportS3 {
    pub stage: String,
    pub models: Vec<ReportBeforeAfter>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ReportBeforeAfter {
    pub model: String,
    pub before_seen: Option<Scores>,
    pub before_unseen: Option<Scores>,
    pub after_seen: Option<Scores>,
    pub after_unseen: Option<Scores>,
}
