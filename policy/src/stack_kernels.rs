//! CALF's per-frame stack (strided 1-D convolutions with ReLU, then the ReLU token projection)
//! on plain f32 slices: forward, and backward to every parameter and, when asked, to the scans.
//! `flex_calf.rs` makes these one burn operation on the flex backend.
//!
//! Why not burn's layers: burn's autodiff takes a convolution's weight gradient as a second,
//! dilated convolution with batch and channels swapped, and flex's convolution converts layouts
//! on every call. Here activations stay channels-last ([scan, position, channel]), so that the
//! receptive field of one output position is one contiguous run of `kernel · channels_in`
//! values: im2col is a copy of runs, each layer's forward pass one matrix product
//! (positions × window) · (window × filters), its weight gradient one product colᵀ · ∂Y, and its
//! input gradient ∂Y · Wᵀ folded back (col2im).
//!
//! Work splits into a fixed number of groups of scans (never by the thread count), each done
//! in sub-chunks small enough for the im2col matrix to stay in cache; each group sums its own
//! parameter gradients and the groups are added in order, so the result is bit-identical on any
//! number of threads.

use rayon::prelude::*;

use crate::conv_geometry::{ConvGeometry, StackShape};
use crate::gemm::{MatRef, matmul};

/// Groups the scans split into: enough to keep 16 threads busy, few enough that the per-group
/// gradient sums (one copy of the parameters each) stay small.
const GROUPS: usize = 16;
/// Scans per sub-chunk inside a group: the second layer's im2col matrix is then
/// 8 · 54 · 160 floats (276 KB) at CALF's sizes.
const SUB_SCANS: usize = 8;

/// One convolution with its input and output lengths.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Layer {
    geometry: ConvGeometry,
    len_in: usize,
    len_out: usize,
}

impl Layer {
    /// Width of an im2col row: the receptive field of one output position.
    fn window(&self) -> usize {
        self.geometry.kernel * self.geometry.channels_in
    }
    /// Values per scan at the layer's input and output.
    fn input_len(&self) -> usize {
        self.len_in * self.geometry.channels_in
    }
    fn output_len(&self) -> usize {
        self.len_out * self.geometry.channels_out
    }
    /// The input position that padded position `t` reads, or `None` for a zero.
    fn source(&self, t: usize) -> Option<usize> {
        let (low, len) = (self.geometry.low, self.len_in);
        if t < low {
            self.geometry.circular.then(|| len + t - low)
        } else if t - low < len {
            Some(t - low)
        } else {
            self.geometry.circular.then(|| t - low - len)
        }
    }
    /// For output position p, the taps `j_lo..j_hi` that read the unpadded input, contiguously
    /// from position `p·stride + j_lo − low`.
    fn interior(&self, p: usize) -> (usize, usize) {
        let start = p * self.geometry.stride;
        let j_lo = self.geometry.low.saturating_sub(start).min(self.geometry.kernel);
        let j_hi = (self.len_in + self.geometry.low).saturating_sub(start).min(self.geometry.kernel);
        (j_lo, j_hi.max(j_lo))
    }
}

/// The stack for scans of a given length: each layer's lengths, and the projection's widths.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Plan {
    layers: Vec<Layer>,
    rays: usize,
    token_in: usize,
    token_out: usize,
}

/// The parameters (or their gradients) rearranged for channels-last products: each layer's
/// weight as [kernel · channels_in, channels_out] (row j·C_in + c) and its bias; the
/// projection's weight with its rows in (position, channel) order instead of burn's (channel,
/// position).
#[derive(Clone, Debug)]
pub(crate) struct Weights {
    convs: Vec<(Vec<f32>, Vec<f32>)>,
    token: Vec<f32>,
    token_bias: Vec<f32>,
}

/// The forward pass's values that the backward pass reads: every layer's activations (after
/// ReLU) group by group, and the tokens.
#[derive(Clone, Debug)]
pub(crate) struct Activations {
    pub values: Vec<f32>,
    pub tokens: Vec<f32>,
}

/// Gradients of the stack: at the scans (empty unless asked for) and at the parameters, packed
/// in burn's layout and order (as [`StackShape`] packs them).
#[derive(Clone, Debug)]
pub(crate) struct StackGradients {
    pub scans: Vec<f32>,
    pub params: Vec<f32>,
}

impl Plan {
    /// The plan for `rays`-value scans, or `None` if the layers do not chain (channels, lengths,
    /// a wrap wider than its input) or do not end in `token_in` values.
    pub fn new(shape: &StackShape, rays: usize) -> Option<Self> {
        let (mut len, mut channels) = (rays, 1);
        let mut layers = Vec::with_capacity(shape.layers.len());
        for &geometry in &shape.layers {
            let g = geometry;
            let wraps_too_far = g.circular && (g.low > len || g.high > len);
            let padded = len + g.low + g.high;
            if g.channels_in != channels
                || g.stride == 0
                || g.kernel == 0
                || wraps_too_far
                || padded < g.kernel
            {
                return None;
            }
            let len_out = (padded - g.kernel) / g.stride + 1;
            layers.push(Layer { geometry, len_in: len, len_out });
            (len, channels) = (len_out, g.channels_out);
        }
        (len * channels == shape.token_in && !layers.is_empty()).then_some(Self {
            layers,
            rays,
            token_in: shape.token_in,
            token_out: shape.token_out,
        })
    }

    pub fn token_out(&self) -> usize {
        self.token_out
    }

    /// Activation values kept per scan (all layers).
    fn per_scan(&self) -> usize {
        self.layers.iter().map(Layer::output_len).sum()
    }

    /// Number of packed parameters in burn's order.
    pub fn param_count(&self) -> usize {
        let convs: usize =
            self.layers.iter().map(|l| l.window() * l.geometry.channels_out + l.geometry.channels_out).sum();
        convs + self.token_in * self.token_out + self.token_out
    }

    /// Scans per group for `m` scans: the groups are fixed by `m`, never by the thread count.
    fn group_scans(&self, m: usize) -> usize {
        m.div_ceil(GROUPS).max(SUB_SCANS)
    }

    /// Rearranges the packed parameters (burn's layout) for the products; `None` if the count
    /// is not this plan's.
    pub fn weights(&self, packed: &[f32]) -> Option<Weights> {
        if packed.len() != self.param_count() {
            return None;
        }
        let mut rest = packed;
        let mut take = |n: usize| {
            let (head, tail) = rest.split_at(n);
            rest = tail;
            head
        };
        let mut convs = Vec::with_capacity(self.layers.len());
        for l in &self.layers {
            let w = take(l.window() * l.geometry.channels_out);
            let mut r = vec![0.0; w.len()];
            for (ours, burns) in conv_indices(&l.geometry) {
                r[ours] = w[burns];
            }
            convs.push((r, take(l.geometry.channels_out).to_vec()));
        }
        let (t, w) = (self.token_out, take(self.token_in * self.token_out));
        let mut token = vec![0.0; w.len()];
        for (ours, burns) in self.token_rows() {
            token[ours..ours + t].copy_from_slice(&w[burns..burns + t]);
        }
        Some(Weights { convs, token, token_bias: take(self.token_out).to_vec() })
    }

    /// Where each projection row of `token_out` values starts, ours and burn's: the last
    /// convolution's output flattened as (position, channel) here, (channel, position) in burn.
    fn token_rows(&self) -> impl Iterator<Item = (usize, usize)> {
        let (len, channels) = self.layers.last().map_or((0, 0), |l| (l.len_out, l.geometry.channels_out));
        let t = self.token_out;
        (0..channels).flat_map(move |c| (0..len).map(move |p| ((p * channels + c) * t, (c * len + p) * t)))
    }

    /// The input of layer `i` for the `ns` scans from `sub`: the scans themselves for the first,
    /// else the previous layer's block of `earlier` (a group's activations up to layer `i`).
    fn layer_input<'a>(
        &self,
        i: usize,
        sub: usize,
        ns: usize,
        scans: &'a [f32],
        earlier: &'a [f32],
        blocks: &[usize],
    ) -> &'a [f32] {
        let len = self.layers[i].input_len();
        if i == 0 {
            &scans[sub * len..(sub + ns) * len]
        } else {
            &earlier[blocks[i - 1] + sub * len..][..ns * len]
        }
    }

    /// Tokens [m, token_out] of `m` scans ([m, rays], row-major), and the activations the
    /// backward pass needs.
    pub fn forward(&self, scans: &[f32], weights: &Weights) -> Activations {
        let m = scans.len() / self.rays.max(1);
        let gs = self.group_scans(m);
        let mut values = vec![0.0; m * self.per_scan()];
        let mut tokens = vec![0.0; m * self.token_out];
        values
            .par_chunks_mut(gs * self.per_scan())
            .zip(tokens.par_chunks_mut(gs * self.token_out))
            .zip(scans.par_chunks(gs * self.rays))
            .for_each(|((values, tokens), scans)| self.forward_group(scans, weights, values, tokens));
        Activations { values, tokens }
    }

    /// Offsets of each layer's block inside a group's activations for `n` scans.
    fn blocks(&self, n: usize) -> Vec<usize> {
        let mut offsets = Vec::with_capacity(self.layers.len() + 1);
        let mut at = 0;
        for l in &self.layers {
            offsets.push(at);
            at += n * l.output_len();
        }
        offsets.push(at);
        offsets
    }

    fn forward_group(&self, scans: &[f32], weights: &Weights, values: &mut [f32], tokens: &mut [f32]) {
        let n = scans.len() / self.rays;
        let blocks = self.blocks(n);
        let mut col = Vec::new();
        for sub in (0..n).step_by(SUB_SCANS) {
            let ns = SUB_SCANS.min(n - sub);
            for (i, (l, (w, b))) in self.layers.iter().zip(&weights.convs).enumerate() {
                let (before, after) = values.split_at_mut(blocks[i]);
                let input = self.layer_input(i, sub, ns, scans, before, &blocks);
                let output = &mut after[sub * l.output_len()..][..ns * l.output_len()];
                im2col(l, input, ns, &mut col);
                let (rows, c_out) = (ns * l.len_out, l.geometry.channels_out);
                matmul(
                    output,
                    c_out,
                    rows,
                    c_out,
                    l.window(),
                    MatRef::rows(&col, l.window()),
                    MatRef::rows(w, c_out),
                    false,
                    false,
                );
                bias_relu(output, b);
            }
        }
        let last = &values[blocks[self.layers.len() - 1]..blocks[self.layers.len()]];
        let t = self.token_out;
        matmul(
            tokens,
            t,
            n,
            t,
            self.token_in,
            MatRef::rows(last, self.token_in),
            MatRef::rows(&weights.token, t),
            false,
            false,
        );
        bias_relu(tokens, &weights.token_bias);
    }

    /// The gradients at the parameters (and at the scans if `scans_grad`) of ⟨tokens, ∂L/∂tokens⟩.
    pub fn backward(
        &self,
        scans: &[f32],
        weights: &Weights,
        activations: &Activations,
        d_tokens: &[f32],
        scans_grad: bool,
    ) -> StackGradients {
        let m = scans.len() / self.rays.max(1);
        let gs = self.group_scans(m);
        let mut d_scans = if scans_grad { vec![0.0; scans.len()] } else { Vec::new() };
        let d_scan_chunks: Vec<&mut [f32]> = if scans_grad {
            d_scans.chunks_mut(gs * self.rays).collect()
        } else {
            (0..m.div_ceil(gs)).map(|_| <&mut [f32]>::default()).collect()
        };
        let groups: Vec<Weights> = d_scan_chunks
            .into_par_iter()
            .zip(scans.par_chunks(gs * self.rays))
            .zip(activations.values.par_chunks(gs * self.per_scan()))
            .zip(activations.tokens.par_chunks(gs * self.token_out))
            .zip(d_tokens.par_chunks(gs * self.token_out))
            .map(|((((d_scans, scans), values), tokens), d_tokens)| {
                self.backward_group(scans, weights, values, tokens, d_tokens, d_scans)
            })
            .collect();
        StackGradients { scans: d_scans, params: self.pack(groups) }
    }

    fn zero_gradients(&self) -> Weights {
        Weights {
            convs: self
                .layers
                .iter()
                .map(|l| {
                    (vec![0.0; l.window() * l.geometry.channels_out], vec![0.0; l.geometry.channels_out])
                })
                .collect(),
            token: vec![0.0; self.token_in * self.token_out],
            token_bias: vec![0.0; self.token_out],
        }
    }

    /// One group's gradients; writes ∂L/∂scans into `d_scans` when it is not empty.
    fn backward_group(
        &self,
        scans: &[f32],
        weights: &Weights,
        values: &[f32],
        tokens: &[f32],
        d_tokens: &[f32],
        d_scans: &mut [f32],
    ) -> Weights {
        let n = scans.len() / self.rays;
        let blocks = self.blocks(n);
        let mut grads = self.zero_gradients();
        let (t, top) = (self.token_out, self.layers.len() - 1);

        // Projection: G = ∂L/∂tokens ⊙ 1{tokens > 0}; ∂W = Fᵀ·G, ∂b = Σ G, ∂F = G·Wᵀ.
        let g: Vec<f32> = d_tokens.iter().zip(tokens).map(|(&d, &y)| if y > 0.0 { d } else { 0.0 }).collect();
        column_sums(&g, t, &mut grads.token_bias);
        let features = &values[blocks[top]..blocks[top + 1]];
        matmul(
            &mut grads.token,
            t,
            self.token_in,
            t,
            n,
            MatRef::transposed(features, self.token_in),
            MatRef::rows(&g, t),
            false,
            false,
        );
        let mut d_features = vec![0.0; n * self.token_in];
        matmul(
            &mut d_features,
            self.token_in,
            n,
            self.token_in,
            t,
            MatRef::rows(&g, t),
            MatRef::transposed(&weights.token, t),
            false,
            false,
        );

        let (mut col, mut d_col, mut d_input) = (Vec::new(), Vec::new(), Vec::new());
        for sub in (0..n).step_by(SUB_SCANS) {
            let ns = SUB_SCANS.min(n - sub);
            let mut d_output = d_features[sub * self.token_in..(sub + ns) * self.token_in].to_vec();
            for i in (0..=top).rev() {
                let l = &self.layers[i];
                let (c_out, window, rows) = (l.geometry.channels_out, l.window(), ns * l.len_out);
                // ∂Y through the ReLU, whose output is the stored activation.
                let output = &values[blocks[i] + sub * l.output_len()..][..ns * l.output_len()];
                for (d, &y) in d_output.iter_mut().zip(output) {
                    if y <= 0.0 {
                        *d = 0.0;
                    }
                }
                let (w, db) = &mut grads.convs[i];
                column_sums(&d_output, c_out, db);
                let input = self.layer_input(i, sub, ns, scans, values, &blocks);
                im2col(l, input, ns, &mut col);
                matmul(
                    w,
                    c_out,
                    window,
                    c_out,
                    rows,
                    MatRef::transposed(&col, window),
                    MatRef::rows(&d_output, c_out),
                    true,
                    false,
                );
                if i == 0 && d_scans.is_empty() {
                    break;
                }
                d_col.resize(rows * window, 0.0);
                let w_t = MatRef::transposed(&weights.convs[i].0, c_out);
                matmul(
                    &mut d_col,
                    window,
                    rows,
                    window,
                    c_out,
                    MatRef::rows(&d_output, c_out),
                    w_t,
                    false,
                    false,
                );
                col2im(l, &d_col, ns, &mut d_input);
                std::mem::swap(&mut d_output, &mut d_input);
            }
            if !d_scans.is_empty() {
                d_scans[sub * self.rays..(sub + ns) * self.rays].copy_from_slice(&d_output);
            }
        }
        grads
    }

    /// The groups' gradients added in group order, packed in burn's layout.
    fn pack(&self, groups: Vec<Weights>) -> Vec<f32> {
        let mut total = self.zero_gradients();
        for g in groups {
            for ((tw, tb), (w, b)) in total.convs.iter_mut().zip(g.convs) {
                add(tw, &w);
                add(tb, &b);
            }
            add(&mut total.token, &g.token);
            add(&mut total.token_bias, &g.token_bias);
        }
        let mut packed = Vec::with_capacity(self.param_count());
        for (l, (w, b)) in self.layers.iter().zip(&total.convs) {
            let start = packed.len();
            packed.resize(start + w.len(), 0.0);
            for (ours, burns) in conv_indices(&l.geometry) {
                packed[start + burns] = w[ours];
            }
            packed.extend_from_slice(b);
        }
        let (t, start) = (self.token_out, packed.len());
        packed.resize(start + self.token_in * t, 0.0);
        for (ours, burns) in self.token_rows() {
            packed[start + burns..start + burns + t].copy_from_slice(&total.token[ours..ours + t]);
        }
        packed.extend_from_slice(&total.token_bias);
        packed
    }
}

/// (ours, burn's) index of every weight of a layer: ours [j·C_in + c, o], burn's [o, c, j].
fn conv_indices(g: &ConvGeometry) -> impl Iterator<Item = (usize, usize)> {
    let (c_in, c_out, k) = (g.channels_in, g.channels_out, g.kernel);
    (0..c_out).flat_map(move |o| {
        (0..c_in).flat_map(move |c| (0..k).map(move |j| ((j * c_in + c) * c_out + o, (o * c_in + c) * k + j)))
    })
}

/// The im2col matrix of `n` scans' channels-last inputs: row (scan, p) holds the receptive
/// field of output position p, tap-major ([j · C_in + c]).
fn im2col(l: &Layer, input: &[f32], n: usize, col: &mut Vec<f32>) {
    let (c, window) = (l.geometry.channels_in, l.window());
    col.resize(n * l.len_out * window, 0.0);
    for (s, x) in input.chunks_exact(l.input_len()).take(n).enumerate() {
        for p in 0..l.len_out {
            let row = &mut col[(s * l.len_out + p) * window..][..window];
            let start = p * l.geometry.stride;
            let (j_lo, j_hi) = l.interior(p);
            if j_hi > j_lo {
                let q = start + j_lo - l.geometry.low;
                row[j_lo * c..j_hi * c].copy_from_slice(&x[q * c..(q + j_hi - j_lo) * c]);
            }
            for j in (0..j_lo).chain(j_hi..l.geometry.kernel) {
                let tap = &mut row[j * c..(j + 1) * c];
                match l.source(start + j) {
                    Some(q) => tap.copy_from_slice(&x[q * c..(q + 1) * c]),
                    None => tap.fill(0.0),
                }
            }
        }
    }
}

/// The adjoint of [`im2col`]: every im2col entry's gradient added back to the input value it
/// was copied from (wrapped taps to the other end of the scan, zero taps nowhere).
fn col2im(l: &Layer, d_col: &[f32], n: usize, d_input: &mut Vec<f32>) {
    let (c, window) = (l.geometry.channels_in, l.window());
    d_input.clear();
    d_input.resize(n * l.input_len(), 0.0);
    for (s, dx) in d_input.chunks_exact_mut(l.input_len()).enumerate() {
        for p in 0..l.len_out {
            let row = &d_col[(s * l.len_out + p) * window..][..window];
            let start = p * l.geometry.stride;
            let (j_lo, j_hi) = l.interior(p);
            if j_hi > j_lo {
                let q = start + j_lo - l.geometry.low;
                add(&mut dx[q * c..(q + j_hi - j_lo) * c], &row[j_lo * c..j_hi * c]);
            }
            for j in (0..j_lo).chain(j_hi..l.geometry.kernel) {
                if let Some(q) = l.source(start + j) {
                    add(&mut dx[q * c..(q + 1) * c], &row[j * c..(j + 1) * c]);
                }
            }
        }
    }
}

fn add(dst: &mut [f32], src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += s;
    }
}

/// `y ← max(0, y + b)` row by row.
fn bias_relu(y: &mut [f32], bias: &[f32]) {
    for row in y.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v = (*v + b).max(0.0);
        }
    }
}

/// `sums += Σ_rows x` for row-major x with `width` columns.
fn column_sums(x: &[f32], width: usize, sums: &mut [f32]) {
    for row in x.chunks_exact(width) {
        add(sums, row);
    }
}
