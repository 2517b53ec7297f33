//! Data parallelism on one machine: a batch split into shards, each rolled out and
//! back-propagated on its own thread, the gradients summed.
//!
//! candle multi-threads only its matmuls, and at the tiny models' sizes its thread pool costs
//! more than it saves (`icod run --threads`), so a training step otherwise keeps one core busy.
//! Shards use the others. What a run computes depends on the number of shards, which is a
//! setting, and never on the threads or cores there are: each shard draws from its own RNG,
//! seeded from the run's RNG in shard order, and gradients are summed in shard order.

use candle::backprop::GradStore;
use candle::{Result, Tensor, Var};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// `items` in `k` contiguous parts whose lengths differ by at most one (fewer when there are
/// fewer items than `k`; never an empty part).
pub fn split<T>(items: &[T], k: usize) -> Vec<&[T]> {
    let k = k.clamp(1, items.len().max(1));
    let (base, extra) = (items.len() / k, items.len() % k);
    let mut out = Vec::with_capacity(k);
    let mut start = 0;
    for i in 0..k {
        let len = base + usize::from(i < extra);
        out.push(&items[start..start + len]);
        start += len;
    }
    out
}

/// Boundaries that cut items of `sizes` into at most `k` contiguous runs of about equal total
/// size (each run non-empty): `[0, b1, …, len]`.
pub fn balanced_bounds(sizes: &[usize], k: usize) -> Vec<usize> {
    let total: usize = sizes.iter().sum();
    let k = k.clamp(1, sizes.len().max(1));
    let mut bounds = vec![0];
    let mut acc = 0usize;
    for i in 0..sizes.len().saturating_sub(1) {
        acc += sizes[i];
        if bounds.len() == k {
            break;
        }
        // Cut after item i once the run reaches its share, or when taking the next item
        // would overshoot the share by more than stopping here falls short of it.
        let share = (total * bounds.len()) as i128;
        let here = (acc * k) as i128 - share;
        let next = ((acc + sizes[i + 1]) * k) as i128 - share;
        if here >= 0 || here.abs() <= next.abs() {
            bounds.push(i + 1);
        }
    }
    bounds.push(sizes.len());
    bounds.dedup();
    bounds
}

/// Element counts from which spreading per-variable work over threads pays: below it, thread
/// start-up costs more than the work (the tiny presets stay on one thread).
pub const PARALLEL_ELEMENTS: usize = 1 << 22;

/// Runs `f` on every item of `items`, the items cut into `threads` contiguous runs of about
/// equal `size` each on its own thread (inline for one), results in item order. `f` sees each
/// item alone, so the results do not depend on `threads`.
pub fn map_balanced<T: Send, R: Send>(
    items: &mut [T],
    threads: usize,
    size: impl Fn(&T) -> usize,
    f: impl Fn(&mut T) -> R + Sync,
) -> Vec<R> {
    let sizes: Vec<usize> = items.iter().map(&size).collect();
    let bounds = balanced_bounds(&sizes, threads);
    if bounds.len() <= 2 {
        return items.iter_mut().map(&f).collect();
    }
    let mut runs = Vec::with_capacity(bounds.len() - 1);
    let mut rest = items;
    for w in bounds.windows(2) {
        let (run, tail) = rest.split_at_mut(w[1] - w[0]);
        runs.push(run);
        rest = tail;
    }
    std::thread::scope(|s| {
        let f = &f;
        let handles: Vec<_> = runs
            .into_iter()
            .map(|run| s.spawn(move || run.iter_mut().map(f).collect::<Vec<R>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    })
}

/// One seed per shard, drawn from the run's RNG in shard order.
pub fn shard_seeds(rng: &mut ChaCha8Rng, k: usize) -> Vec<u64> {
    (0..k).map(|_| rng.gen()).collect()
}

/// Runs `f` on every item, each on its own thread (inline when there is one), and returns the
/// results in item order.
pub fn parallel_map<T: Sync, R: Send>(items: &[T], f: impl Fn(usize, &T) -> R + Sync) -> Vec<R> {
    if items.len() <= 1 {
        return items.iter().enumerate().map(|(i, x)| f(i, x)).collect();
    }
    std::thread::scope(|s| {
        let f = &f;
        let handles: Vec<_> = items
            .iter()
            .enumerate()
            .map(|(i, x)| s.spawn(move || f(i, x)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    })
}

/// The sum of the shards' gradients for `vars`, in shard order. Each variable's sum is its
/// own, so large models sum on as many threads as there are shards, with the same result.
///
/// The first shard's gradient is the accumulator: the others are added into its memory when
/// nothing else holds that tensor (`GradStore::accumulate`, the vendored candle's in-place
/// add), so the sum needs no second copy of the model's gradients (632 MB for paper-l). It
/// was not measurably faster on its own: the word table's gradient, written only at the
/// looked-up rows, still has its untouched pages faulted in when the others are added to it.
/// A gradient another entry shares is summed out of place: same bits either way.
pub fn sum_grads(mut stores: Vec<GradStore>, vars: &[Var]) -> Result<GradStore> {
    let Some(mut total) = (!stores.is_empty()).then(|| stores.remove(0)) else {
        candle::bail!("no gradients to sum");
    };
    if stores.is_empty() {
        return Ok(total);
    }
    let elements: usize = vars.iter().map(|v| v.elem_count()).sum();
    let threads = if elements >= PARALLEL_ELEMENTS {
        stores.len() + 1
    } else {
        1
    };
    // N.B. removed, not cloned: a second handle would make every first gradient look shared.
    let mut work: Vec<(&Var, Option<Tensor>)> = vars
        .iter()
        .map(|v| (v, total.remove(v.as_tensor())))
        .collect();
    let sums = map_balanced(
        &mut work,
        threads,
        |(v, _)| v.elem_count(),
        |(var, first)| -> Result<Option<Tensor>> {
            let mut sum = GradStore::default();
            if let Some(first) = first.take() {
                sum.insert(var.as_tensor(), first);
            }
            for store in &stores {
                if let Some(g) = store.get(var.as_tensor()) {
                    sum.accumulate(var.as_tensor(), g)?;
                }
            }
            Ok(sum.remove(var.as_tensor()))
        },
    );
    for (var, sum) in vars.iter().zip(sums) {
        if let Some(sum) = sum? {
            total.insert(var.as_tensor(), sum);
        }
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{Device, Tensor};

    #[test]
    fn balanced_bounds_cut_by_size_and_map_balanced_keeps_order() {
        assert_eq!(balanced_bounds(&[5, 5, 5, 5], 2), vec![0, 2, 4]);
        assert_eq!(balanced_bounds(&[100, 1, 1, 1], 2), vec![0, 1, 4]);
        assert_eq!(balanced_bounds(&[1, 1, 1, 100], 2), vec![0, 3, 4]);
        assert_eq!(balanced_bounds(&[3], 4), vec![0, 1]);
        assert_eq!(balanced_bounds(&[], 2), vec![0]);
        for threads in 1..5 {
            let mut xs: Vec<usize> = (0..9).collect();
            let got = map_balanced(
                &mut xs,
                threads,
                |&x| x + 1,
                |x| {
                    *x *= 10;
                    *x + 1
                },
            );
            assert_eq!(got, (0..9).map(|x| x * 10 + 1).collect::<Vec<_>>());
            assert_eq!(xs, (0..9).map(|x| x * 10).collect::<Vec<_>>());
        }
    }

    #[test]
    fn split_keeps_order_and_balances() {
        let xs: Vec<u32> = (0..7).collect();
        let parts = split(&xs, 3);
        assert_eq!(parts, vec![&[0, 1, 2][..], &[3, 4], &[5, 6]]);
        assert_eq!(split(&xs[..2], 4), vec![&[0][..], &[1]]);
        assert_eq!(split(&xs, 1), vec![&xs[..]]);
        assert_eq!(split::<u32>(&[], 2).len(), 1);
    }

    #[test]
    fn summed_shard_gradients_equal_the_gradient_of_the_whole() {
        let dev = Device::Cpu;
        let w = Var::new(&[1.0f32, -2.0, 0.5], &dev).unwrap();
        let x = Tensor::new(
            &[[1.0f32, 2.0, 3.0], [0.5, -1.0, 2.0], [4.0, 0.0, -1.0]],
            &dev,
        )
        .unwrap();
        let loss_of = |rows: &Tensor| {
            rows.broadcast_mul(w.as_tensor())
                .unwrap()
                .sum(1)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let whole = loss_of(&x).backward().unwrap();
        let stores = parallel_map(&[(0, 1), (1, 2)], |_, &(start, len)| {
            loss_of(&x.narrow(0, start, len).unwrap())
                .backward()
                .unwrap()
        });
        let summed = sum_grads(stores, std::slice::from_ref(&w)).unwrap();
        let a = whole.get(w.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let b = summed.get(w.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in a.iter().zip(&b) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    /// The first shard's gradients are summed into in place; one tensor that is the gradient
    /// of two variables must still give each variable its own sum, and a first store whose
    /// variable has no gradient takes the next shard's.
    #[test]
    fn shard_sums_stay_apart_when_variables_share_a_gradient_tensor() {
        let dev = Device::Cpu;
        let a = Var::new(&[0f32, 0.0], &dev).unwrap();
        let b = Var::new(&[0f32, 0.0], &dev).unwrap();
        let c = Var::new(&[0f32], &dev).unwrap();
        let shared = Tensor::new(&[1f32, 2.0], &dev).unwrap();
        let mut first = GradStore::default();
        first.insert(a.as_tensor(), shared.clone());
        first.insert(b.as_tensor(), shared);
        let mut second = GradStore::default();
        second.insert(a.as_tensor(), Tensor::new(&[10f32, 20.0], &dev).unwrap());
        second.insert(b.as_tensor(), Tensor::new(&[100f32, 200.0], &dev).unwrap());
        second.insert(c.as_tensor(), Tensor::new(&[7f32], &dev).unwrap());
        let mut third = GradStore::default();
        third.insert(a.as_tensor(), Tensor::new(&[0.5f32, 0.25], &dev).unwrap());
        let vars = [a.clone(), b.clone(), c.clone()];
        let summed = sum_grads(vec![first, second, third], &vars).unwrap();
        let of = |v: &Var| summed.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(of(&a), vec![11.5, 22.25]);
        assert_eq!(of(&b), vec![101.0, 202.0]);
        assert_eq!(of(&c), vec![7.0]);
    }
}
