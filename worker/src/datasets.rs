//! The one dataset a worker keeps open between jobs (issue 19), so that a stage and the
//! evaluations and stages after it that read the same dataset open it once.

use std::path::Path;
use std::sync::Arc;

use icod_api::spec::DatasetSpec;
use icod_distill::env::Dataset;
use icod_distill::train::data::open_dataset;

/// The dataset the worker's last stage or evaluation opened, by its spec (as JSON), for the
/// next of the same spec: a lone worker scores its stage's candidates right after training it,
/// and the next stage of the chain reads the same dataset. Opening it again cost each stage's
/// first evaluation 0.2 s on the demo's synthetic houses (issue 19), and costs far more on
/// R2R's features.
#[derive(Default)]
pub(crate) struct DatasetCache {
    spec: String,
    dataset: Option<Arc<Dataset>>,
}

impl DatasetCache {
    /// The kept dataset if it is `spec`'s. Another spec's is dropped here, before the caller
    /// opens its own: two datasets are never held at once.
    pub(crate) fn get(&mut self, spec: &DatasetSpec) -> Option<Arc<Dataset>> {
        if self.spec != spec_key(spec) {
            self.dataset = None;
        }
        self.dataset.clone()
    }

    /// Keeps `dataset`, opened for `spec`, for the next job.
    pub(crate) fn keep(&mut self, spec: &DatasetSpec, dataset: Arc<Dataset>) {
        self.spec = spec_key(spec);
        self.dataset = Some(dataset);
    }
}

fn spec_key(spec: &DatasetSpec) -> String {
    serde_json::to_string(spec).expect("a dataset spec serializes")
}

/// `cached` if there is one, else the dataset of `spec` opened (blocking).
pub(crate) fn open_shared(
    cached: Option<Arc<Dataset>>,
    spec: &DatasetSpec,
    cache: &Path,
    data_root: &Path,
) -> anyhow::Result<Arc<Dataset>> {
    match cached {
        Some(dataset) => Ok(dataset),
        None => Ok(Arc::new(open_dataset(spec, cache, data_root)?)),
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use icod_api::spec::{DatasetSpec, SyntheticSpec};

    use super::{open_shared, DatasetCache};

    fn synthetic(seed: u64) -> DatasetSpec {
        DatasetSpec::Synthetic(SyntheticSpec {
            seed,
            houses: Some(2),
            unseen_houses: Some(1),
            paths_per_house: Some(2),
            feature_dim: Some(8),
            noise: None,
        })
    }

    #[test]
    fn a_kept_dataset_serves_its_spec_and_is_dropped_before_another_opens() {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (synthetic(1), synthetic(2));
        let mut cache = DatasetCache::default();
        assert!(cache.get(&a).is_none(), "nothing kept yet");
        let opened = open_shared(None, &a, tmp.path(), tmp.path()).unwrap();
        cache.keep(&a, opened.clone());
        let again = cache.get(&a).expect("the same spec is served");
        assert!(Arc::ptr_eq(&again, &opened), "not opened a second time");
        let served = open_shared(Some(again.clone()), &a, tmp.path(), tmp.path()).unwrap();
        assert!(Arc::ptr_eq(&served, &opened));
        let weak = Arc::downgrade(&opened);
        drop((opened, again, served));
        assert!(cache.get(&b).is_none(), "another spec is not served");
        assert!(weak.upgrade().is_none(), "and the kept dataset is gone");
    }
}
