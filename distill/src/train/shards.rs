//! Data parallelism on one machine: a batch split into shards, each rolled out and
//! back-propagated on its own thread, the gradients summed.
//!
//! candle multi-threads only its matmuls, and at the tiny models' sizes its thread pool costs
//! more than it saves (`icod run --threads`), so a training step otherwise keeps one core busy.
//! Shards use the others. What a run computes depends on the number of shards, which is a
//! setting, and never on the threads or cores there are: each shard draws from its own RNG,
//! seeded from the run's RNG in shard order, and gradients are summed in shard order.

use candle::backprop::GradStore;
use candle::{Result, Var};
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

/// The sum of the shards' gradients for `vars`, in shard order.
pub fn sum_grads(mut stores: Vec<GradStore>, vars: &[Var]) -> Result<GradStore> {
    let Some(mut total) = (!stores.is_empty()).then(|| stores.remove(0)) else {
        candle::bail!("no gradients to sum");
    };
    for store in &stores {
        for var in vars {
            let Some(g) = store.get(var.as_tensor()) else {
                continue;
            };
            let sum = match total.get(var.as_tensor()) {
                Some(t) => (t + g)?,
                None => g.clone(),
            };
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
}
