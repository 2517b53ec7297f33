//! The navigation environment: R2R-format datasets (annotations, Matterport connectivity
//! graphs, panorama features), the tokenizer, shortest paths, and synthetic houses.

pub mod dataset;
pub mod error;
pub mod features;
pub mod graph;
pub mod subwords;
pub mod synth;
pub mod text_tokenizer;
pub mod tokenizer;

pub use dataset::{Dataset, DatasetStats, Episode, PathRecord, SplitStats};
pub use error::EnvError;
pub use features::FeatureStore;
pub use graph::{NavGraph, Neighbour, Viewpoint};
pub use subwords::Subwords;
pub use text_tokenizer::TextTokenizer;
pub use tokenizer::Vocab;
