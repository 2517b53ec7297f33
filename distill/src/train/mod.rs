//! Training: rollouts with graph memory, the optimizer, checkpoints and the stage runners.

pub mod bench_step;
pub mod checkpoint;
pub mod data;
pub mod distill;
pub mod grounding;
pub mod init_weights;
pub mod kd_loss;
pub mod loss;
pub mod memory;
pub mod optim;
pub mod reporter;
pub mod rollout;
pub mod s1;
pub mod shards;
pub mod stage;
pub mod stage_dir;
pub mod step_twin;
pub mod torch_file;
pub mod torch_names;
pub mod trainer;
pub mod validation;

pub use reporter::{CheckpointKind, MemoryReporter, MetricPoint, Reporter};
pub use stage::{run_stage, ModelOutcome, StageInputs, StageOutcome};
pub use stage_dir::StageDir;
