//! TQC's quantile Huber loss (κ = 1) of current atoms θ [B, N, M] against target atoms y [B, K]:
//!
//! L = 1/(B·N·M·K) · Σ_{b,n,m,k} |τ_m − 1{δ < 0}| · H(δ),  δ = y_bk − θ_bnm,  τ_m = (m + ½)/M,
//!
//! with the Huber H written branch-free as c·(δ − c/2), c = clamp(δ, −1, 1). Its gradient has a
//! closed form, ∂L/∂θ_bnm = −1/(B·N·M·K) · Σ_k |τ_m − 1{δ < 0}| · c.
//!
//! Two implementations: [`quantile_huber_loss`] builds the [B, N, M, K] tensor and lets
//! autodiff differentiate it (any device; the GPU form), and [`fused_quantile_huber`] computes
//! the value and the gradient in one pass over rows on the CPU without materialising it, and
//! hands autodiff a surrogate Σ θ·g with g detached, whose gradient is g. Eager autodiff of
//! the tensor form streams some 27 passes of a 14.7 MB tensor at batch 256 (5 × 25 × 115
//! atoms); the fused pass reads θ and y once.

use burn::prelude::*;
use rayon::prelude::*;

/// The tensor form (mean over B × N × M × K), differentiated by autodiff.
pub fn quantile_huber_loss(
    current: Tensor<3>,
    target: Tensor<2>,
    b: usize,
    quantiles: usize,
    keep: usize,
    device: &Device,
) -> Tensor<1> {
    let delta = target.reshape([b, 1, 1, keep]) - current.unsqueeze_dim::<4>(3); // [B, N, M, K]
    let abs = delta.clone().abs();
    let clipped = abs.clone().clamp_max(1.0);
    let huber = clipped.clone().powf_scalar(2.0).mul_scalar(0.5) + (abs - clipped);
    let taus: Vec<f32> = (0..quantiles).map(|m| (m as f32 + 0.5) / quantiles as f32).collect();
    let tau = Tensor::<4>::from_data(TensorData::new(taus, [1, 1, quantiles, 1]), device);
    let below = delta.detach().lower_elem(0.0).float();
    let weight = (tau - below).abs();
    (weight * huber).mean()
}

/// The loss value and ∂L/∂θ, row-major like `current` ([B, N·M] flattened), from the current
/// atoms (B × N × M values) and the target atoms (B × K). Rows are split over rayon's pool;
/// every sum runs in a fixed order, so the result is the same for any thread count.
pub fn quantile_huber_value_and_gradient(
    current: &[f32],
    target: &[f32],
    b: usize,
    quantiles: usize,
    keep: usize,
) -> (f32, Vec<f32>) {
    let per_row = current.len() / b.max(1);
    let scale = 1.0 / (current.len() * keep) as f32;
    let taus: Vec<f32> = (0..quantiles).map(|m| (m as f32 + 0.5) / quantiles as f32).collect();
    let mut grad = vec![0.0f32; current.len()];
    let row_sums: Vec<f64> = grad
        .par_chunks_mut(per_row)
        .zip(current.par_chunks(per_row))
        .zip(target.par_chunks(keep))
        .map(|((g_row, theta_row), y_row)| row_value_and_gradient(g_row, theta_row, y_row, &taus, scale))
        .collect();
    let total: f64 = row_sums.iter().sum();
    ((total * f64::from(scale)) as f32, grad)
}

/// How many target atoms one atom's sums run over side by side: independent accumulators
/// that the compiler keeps in vector registers (two AVX2 registers), instead of one serial
/// chain of additions per atom.
const LANES: usize = 16;

/// One row of [`quantile_huber_value_and_gradient`]: writes ∂L/∂θ for the row's atoms into
/// `g_row` and returns the row's unscaled loss sum. Compiled for AVX2+FMA and SSE4.1 with
/// runtime dispatch; no operation is fused, so every version gives the same bits.
#[multiversion::multiversion(targets("x86_64+avx2+fma", "x86_64+sse4.1"))]
fn row_value_and_gradient(
    g_row: &mut [f32],
    theta_row: &[f32],
    y_row: &[f32],
    taus: &[f32],
    scale: f32,
) -> f64 {
    let (whole, rest) = y_row.split_at(y_row.len() / LANES * LANES);
    let mut row_sum = 0.0f64;
    for (j, (g, &theta)) in g_row.iter_mut().zip(theta_row).enumerate() {
        let tau = taus[j % taus.len()];
        let (mut value, mut slope) = ([0.0f32; LANES], [0.0f32; LANES]);
        let mut add = |lane: usize, y: f32| {
            let delta = y - theta;
            let weight = if delta < 0.0 { 1.0 - tau } else { tau };
            let c = delta.clamp(-1.0, 1.0);
            value[lane] += weight * c * (delta - 0.5 * c);
            slope[lane] += weight * c;
        };
        for chunk in whole.chunks_exact(LANES) {
            for (lane, &y) in chunk.iter().enumerate() {
                add(lane, y);
            }
        }
        for (lane, &y) in rest.iter().enumerate() {
            add(lane, y);
        }
        *g = -slope.iter().sum::<f32>() * scale;
        row_sum += f64::from(value.iter().sum::<f32>());
    }
    row_sum
}

/// The fused form on a CPU device: the value from one pass, and a surrogate whose gradient
/// with respect to `current` is the closed-form ∂L/∂θ (its value is not the loss).
/// Returns (surrogate to call `backward` on, loss value).
pub fn fused_quantile_huber(
    current: Tensor<3>,
    target: Tensor<2>,
    quantiles: usize,
    device: &Device,
) -> (Tensor<1>, f32) {
    let [b, n, m] = current.dims();
    let keep = target.dims()[1];
    let values = |t: TensorData| t.try_to_vec::<f32>().unwrap_or_default();
    let theta = values(current.clone().detach().into_data());
    let y = values(target.into_data());
    let (loss, grad) = quantile_huber_value_and_gradient(&theta, &y, b, quantiles.max(1), keep);
    let grad = Tensor::<3>::from_data(TensorData::new(grad, [b, n, m]), device);
    ((current * grad).sum(), loss)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn quantile_huber_by_hand() {
        let dev = crate::cpu_device();
        let current = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 3.0], [1, 1, 2]), &dev);
        let target = Tensor::<2>::from_data(TensorData::new(vec![1.5f32], [1, 1]), &dev);
        // δ = 1.5 − 0 = 1.5 → H = 1.0, weight |0.25 − 0| = 0.25 → 0.25;
        // δ = 1.5 − 3 = −1.5 → H = 1.0, weight |0.75 − 1| = 0.25 → 0.25. Mean = 0.25.
        let loss = quantile_huber_loss(current, target, 1, 2, 1, &dev);
        let v = loss.into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((v - 0.25).abs() < 1e-6, "{v}");
        let (fused, _) = quantile_huber_value_and_gradient(&[0.0, 3.0], &[1.5], 1, 2, 1);
        assert!((fused - 0.25).abs() < 1e-6, "{fused}");
        let current = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 0.0], [1, 1, 2]), &dev);
        let target = Tensor::<2>::from_data(TensorData::new(vec![0.5f32], [1, 1]), &dev);
        // δ = 0.5 inside the quadratic zone: H = 0.125; weights 0.25 and 0.75: mean 0.0625.
        let v =
            quantile_huber_loss(current, target, 1, 2, 1, &dev).into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((v - 0.0625).abs() < 1e-6, "{v}");
        // Gradient by hand: −(1/2)·(0.25·0.5, 0.75·0.5) = (−0.0625, −0.1875).
        let (value, grad) = quantile_huber_value_and_gradient(&[0.0, 0.0], &[0.5], 1, 2, 1);
        assert!(
            (value - 0.0625).abs() < 1e-7
                && (grad[0] + 0.0625).abs() < 1e-7
                && (grad[1] + 0.1875).abs() < 1e-7
        );
    }

    /// The fused pass gives the tensor form's value and autodiff's gradient, with δ in the
    /// quadratic and both linear zones, at the TQC shape (5 critics × 25 atoms, 115 kept).
    #[test]
    fn the_fused_loss_equals_the_tensor_form() {
        let dev = crate::cpu_device().autodiff();
        let (b, n, m, k) = (7, 5, 25, 115);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let theta: Vec<f32> = (0..b * n * m).map(|_| rng.random_range(-3.0f32..3.0)).collect();
        let y: Vec<f32> = (0..b * k).map(|_| rng.random_range(-3.0f32..3.0)).collect();
        let current =
            || Tensor::<3>::from_data(TensorData::new(theta.clone(), [b, n, m]), &dev).require_grad();
        let target = Tensor::<2>::from_data(TensorData::new(y.clone(), [b, k]), &dev);

        let x = current();
        let loss = quantile_huber_loss(x.clone(), target.clone(), b, m, k, &dev);
        let value = loss.clone().into_data().try_to_vec::<f32>().unwrap()[0];
        let grads = loss.backward();
        let want = x.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();

        let x = current();
        let (surrogate, fused_value) = fused_quantile_huber(x.clone(), target, m, &dev);
        let grads = surrogate.backward();
        let got = x.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
        assert!((fused_value - value).abs() < 1e-5 * value.abs().max(1.0), "{fused_value} vs {value}");
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let scale = want.iter().map(|g| g.abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5 * scale, "largest gradient difference {worst} (largest gradient {scale})");
    }

    /// The same bits with one thread as with the pool.
    #[test]
    fn the_fused_loss_is_the_same_on_any_thread_count() {
        let (b, m, k) = (16, 25, 40);
        let theta: Vec<f32> = (0..b * 2 * m).map(|i| ((i * 37 % 101) as f32 - 50.0) / 20.0).collect();
        let y: Vec<f32> = (0..b * k).map(|i| ((i * 53 % 97) as f32 - 48.0) / 19.0).collect();
        let pooled = quantile_huber_value_and_gradient(&theta, &y, b, m, k);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let single = one.install(|| quantile_huber_value_and_gradient(&theta, &y, b, m, k));
        assert_eq!(pooled.0.to_bits(), single.0.to_bits());
        assert!(pooled.1.iter().zip(&single.1).all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}
