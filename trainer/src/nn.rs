//! The closed set of layers the trainer differentiates, batched, with hand-written backward
//! passes: dense (over `matrixmultiply`'s gemm), tanh, mean aggregation over a graph, L2
//! normalisation, row gather (embeddings) and the diagonal Gaussian's log-density and
//! entropy. Generic over [`Real`] so that the very same code runs in f32 for training and in
//! f64 for the finite-difference gradient checks.
//!
//! Layout: activations are row-major `[rows × features]`; a dense layer's weight is
//! row-major `[out × in]` (the runtime blob's logical layout), its bias `[out]`.

pub use crate::kernels::graph::{JointRows, Neighbours, RowOp};
pub use crate::kernels::loops::L2_EPS;
pub use crate::kernels::Real;

/// A dense layer's shape and where its parameters sit in a flat parameter vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dense {
    /// Inputs.
    pub inputs: usize,
    /// Outputs.
    pub outputs: usize,
    /// Offset of the weight `[out × in]`.
    pub w: usize,
    /// Offset of the bias `[out]`.
    pub b: usize,
}

impl Dense {
    /// Allocates the layer at the end of a parameter layout of length `*len`.
    pub fn alloc(inputs: usize, outputs: usize, len: &mut usize) -> Dense {
        let d = Dense {
            inputs,
            outputs,
            w: *len,
            b: *len + inputs * outputs,
        };
        *len += inputs * outputs + outputs;
        d
    }

    /// The weight slice.
    pub fn weight<'p, R>(&self, p: &'p [R]) -> &'p [R] {
        &p[self.w..self.w + self.inputs * self.outputs]
    }

    /// The bias slice.
    pub fn bias<'p, R>(&self, p: &'p [R]) -> &'p [R] {
        &p[self.b..self.b + self.outputs]
    }

    /// `y = x Wᵀ + b` for `rows` rows.
    #[cfg(test)]
    pub fn forward<R: Real>(&self, p: &[R], x: &[R], rows: usize, y: &mut [R]) {
        self.forward_with(p, None, x, rows, y)
    }

    /// `Dense::forward`, given (optionally) `wt`: the parameters with every weight
    /// transposed ([`crate::model::Model::transposed`]), so that the product reads `Wᵀ`'s
    /// rows directly instead of transposing `W` on each call — the same numbers, bit for
    /// bit. A rollout evaluates fixed parameters thousands of times.
    pub fn forward_with<R: Real>(
        &self,
        p: &[R],
        wt: Option<&[R]>,
        x: &[R],
        rows: usize,
        y: &mut [R],
    ) {
        let (i, o) = (self.inputs, self.outputs);
        let b = self.bias(p);
        for r in y[..rows * o].chunks_exact_mut(o) {
            r.copy_from_slice(b);
        }
        let (w, rsb, csb) = match wt {
            Some(wt) => (&wt[self.w..self.w + i * o], o, 1),
            None => (self.weight(p), 1, i),
        };
        R::gemm(rows, i, o, R::ONE, x, i, 1, w, rsb, csb, R::ONE, y, o, 1);
    }

    /// Writes this layer's `Wᵀ` (`[in × out]`, row-major) into `wt` at the weight's offset.
    pub fn transpose_into<R: Real>(&self, p: &[R], wt: &mut [R]) {
        let (i, o) = (self.inputs, self.outputs);
        let w = self.weight(p);
        let out = &mut wt[self.w..self.w + i * o];
        for (j, row) in w.chunks_exact(i).enumerate() {
            for (k, &v) in row.iter().enumerate() {
                out[k * o + j] = v;
            }
        }
    }

    /// Writes `dx = dy · W[:, cols]`: the input gradient's columns `cols` only (`dx` is
    /// `rows × cols.len()`). Each element is the one [`Dense::backward`] forms.
    pub fn input_gradient_cols<R: Real>(
        &self,
        p: &[R],
        dy: &[R],
        rows: usize,
        cols: std::ops::Range<usize>,
        dx: &mut [R],
    ) {
        let (i, o) = (self.inputs, self.outputs);
        let w = &self.weight(p)[cols.start..];
        R::gemm(
            rows,
            o,
            cols.len(),
            R::ONE,
            dy,
            o,
            1,
            w,
            i,
            1,
            R::ZERO,
            dx,
            cols.len(),
            1,
        );
    }

    /// Given `dy`, accumulates `dW += dyᵀ x`, `db += Σ dy` into `g`, and writes `dx = dy W`
    /// (if asked).
    pub fn backward<R: Real>(
        &self,
        p: &[R],
        x: &[R],
        dy: &[R],
        rows: usize,
        g: &mut [R],
        dx: Option<&mut [R]>,
    ) {
        let (i, o) = (self.inputs, self.outputs);
        {
            let gw = &mut g[self.w..self.w + i * o];
            R::gemm(o, rows, i, R::ONE, dy, 1, o, x, i, 1, R::ONE, gw, i, 1);
        }
        add_row_sums(&dy[..rows * o], o, &mut g[self.b..self.b + o]);
        if let Some(dx) = dx {
            R::gemm(
                rows,
                o,
                i,
                R::ONE,
                dy,
                o,
                1,
                self.weight(p),
                i,
                1,
                R::ZERO,
                dx,
                i,
                1,
            );
        }
    }
}

/// `y = tanh(x)` in place.
pub fn tanh_inplace<R: Real>(x: &mut [R]) {
    R::tanh_slice(x)
}

/// Backward of tanh given its output `y`: `dx = dy · (1 − y²)`, in place on `dy`.
pub fn tanh_backward<R: Real>(y: &[R], dy: &mut [R]) {
    R::tanh_backward_slice(y, dy)
}

/// Row-wise `y = x / max(‖x‖, ε)`; writes the norms into `norms`.
pub fn l2norm_forward<R: Real>(x: &[R], width: usize, y: &mut [R], norms: &mut [R]) {
    R::l2norm_forward_rows(x, width, y, norms)
}

/// Backward of L2 normalisation: `dx = (dy − y (y·dy)) / ‖x‖` (or `dy / ε` when clamped).
pub fn l2norm_backward<R: Real>(y: &[R], norms: &[R], width: usize, dy: &[R], dx: &mut [R]) {
    R::l2norm_backward_rows(y, norms, width, dy, dx)
}

/// Per node row: `[h_i ; mean of h_j over i's neighbours]` (`out` is `[rows × 2d]`).
pub fn concat_mean_forward<R: Real>(
    h: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    out: &mut [R],
) {
    R::row_op(RowOp::ConcatMeanForward {
        h,
        samples,
        nodes,
        d,
        nb,
        out,
    })
}

/// Backward of [`concat_mean_forward`]: `dh` (zeroed by the caller or accumulated into).
pub fn concat_mean_backward<R: Real>(
    dout: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    dh: &mut [R],
) {
    R::row_op(RowOp::ConcatMeanBackward {
        dout,
        samples,
        nodes,
        d,
        nb,
        dh,
    })
}

/// Writes the head's input rows ([`JointRows`]) from node features `h` (`[rows × d]`, `nodes`
/// rows per sample) and the embeddings in `p`.
pub fn joint_rows_forward<R: Real>(
    h: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    p: &[R],
    out: &mut [R],
) {
    R::row_op(RowOp::JointRowsForward {
        h,
        nodes,
        d,
        e,
        p,
        out,
    })
}

/// Backward of [`joint_rows_forward`]: adds each row's node parts into `dh` (zeroed by the
/// caller) and its embedding parts into the gradient `g`, rows in order.
pub fn joint_rows_backward<R: Real>(
    dout: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    dh: &mut [R],
    g: &mut [R],
) {
    R::row_op(RowOp::JointRowsBackward {
        dout,
        nodes,
        d,
        e,
        dh,
        g,
    })
}

/// `gb[j] += Σ_r dy[r][j]` over the rows of `dy` (`width` apart), in row order: a dense
/// layer's bias gradient.
pub fn add_row_sums<R: Real>(dy: &[R], width: usize, gb: &mut [R]) {
    R::row_op(RowOp::AddRowSums { dy, width, gb })
}

/// `log N(a | μ, σ²)` summed over `k` dimensions, for rows of `mean` and `action`, with
/// per-dimension `log σ`.
pub fn gaussian_log_prob<R: Real>(
    mean: &[R],
    log_std: &[R],
    action: &[R],
    k: usize,
    out: &mut [R],
) {
    let half_log_2pi = R::of(0.5 * (2.0 * std::f64::consts::PI).ln());
    for ((m, a), o) in mean
        .chunks_exact(k)
        .zip(action.chunks_exact(k))
        .zip(out.iter_mut())
    {
        let mut s = R::ZERO;
        for j in 0..k {
            let z = (a[j] - m[j]) / log_std[j].exp();
            s -= R::of(0.5) * z * z + log_std[j] + half_log_2pi;
        }
        *o = s;
    }
}

/// Gradients of `Σ_rows w_row · log p(row)` with respect to the mean (per row) and `log σ`
/// (accumulated).
pub fn gaussian_log_prob_backward<R: Real>(
    mean: &[R],
    log_std: &[R],
    action: &[R],
    k: usize,
    w: &[R],
    dmean: &mut [R],
    dlog_std: &mut [R],
) {
    for (((m, a), dm), &wr) in mean
        .chunks_exact(k)
        .zip(action.chunks_exact(k))
        .zip(dmean.chunks_exact_mut(k))
        .zip(w)
    {
        for j in 0..k {
            let s = log_std[j].exp();
            let z = (a[j] - m[j]) / s;
            dm[j] = wr * z / s;
            dlog_std[j] += wr * (z * z - R::ONE);
        }
    }
}

/// Entropy of the diagonal Gaussian, `Σ_j (½ + ½ ln 2π + log σ_j)`; its gradient with
/// respect to each `log σ_j` is 1.
pub fn gaussian_entropy<R: Real>(log_std: &[R]) -> R {
    let c = R::of(0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
    log_std.iter().fold(R::ZERO, |a, &l| a + c + l)
}

/// The worst relative error between `analytic` and central differences of `f` at `x`
/// (step 1e-6; relative to max(|numeric|, |analytic|, `floor`)). For the gradient checks.
#[cfg(test)]
pub(crate) fn worst_fd_error(
    x: &[f64],
    analytic: &[f64],
    floor: f64,
    f: &dyn Fn(&[f64]) -> f64,
) -> f64 {
    let h = 1e-6;
    let mut worst = 0.0f64;
    let mut p = x.to_vec();
    for i in 0..x.len() {
        p[i] = x[i] + h;
        let fp = f(&p);
        p[i] = x[i] - h;
        let fm = f(&p);
        p[i] = x[i];
        let num = (fp - fm) / (2.0 * h);
        worst = worst.max((num - analytic[i]).abs() / num.abs().max(analytic[i].abs()).max(floor));
    }
    worst
}

#[cfg(test)]
mod tests {
    //! Finite-difference gradient checks of every layer, in f64 (relative error ≤ 1e-6,
    //! well inside the 1e-3 a useful gradient needs).
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rand_vec(n: usize, seed: u64) -> Vec<f64> {
        let mut r = rand::rngs::SmallRng::seed_from_u64(seed);
        (0..n).map(|_| r.random_range(-1.0..1.0)).collect()
    }

    /// Checks `analytic` against central differences of `f` at `x`.
    fn check(x: &[f64], f: &dyn Fn(&[f64]) -> f64, analytic: &[f64], what: &str) {
        let worst = worst_fd_error(x, analytic, 1e-3, f);
        assert!(worst < 1e-6, "{what}: worst relative error {worst}");
    }

    #[test]
    fn dense_gradients() {
        let (rows, i, o) = (5, 7, 4);
        let mut len = 0;
        let d = Dense::alloc(i, o, &mut len);
        let p = rand_vec(len, 1);
        let x = rand_vec(rows * i, 2);
        let up = rand_vec(rows * o, 3); // loss = Σ up ⊙ y
        let loss = |p: &[f64], x: &[f64]| {
            let mut y = vec![0.0; rows * o];
            d.forward(p, x, rows, &mut y);
            y.iter().zip(&up).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut g = vec![0.0; len];
        let mut dx = vec![0.0; rows * i];
        d.backward(&p, &x, &up, rows, &mut g, Some(&mut dx));
        check(&p, &|p| loss(p, &x), &g, "dense dW, db");
        check(&x, &|x| loss(&p, x), &dx, "dense dx");
    }

    #[test]
    fn tanh_and_l2norm_gradients() {
        let (rows, w) = (3, 6);
        let x = rand_vec(rows * w, 4);
        let up = rand_vec(rows * w, 5);
        let loss = |x: &[f64]| {
            let mut y = x.to_vec();
            tanh_inplace(&mut y);
            let mut z = vec![0.0; rows * w];
            let mut n = vec![0.0; rows];
            l2norm_forward(&y, w, &mut z, &mut n);
            z.iter().zip(&up).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut y = x.clone();
        tanh_inplace(&mut y);
        let mut z = vec![0.0; rows * w];
        let mut n = vec![0.0; rows];
        l2norm_forward(&y, w, &mut z, &mut n);
        let mut dy = vec![0.0; rows * w];
        l2norm_backward(&z, &n, w, &up, &mut dy);
        tanh_backward(&y, &mut dy);
        check(&x, &loss, &dy, "tanh ∘ l2norm");
    }

    #[test]
    fn mean_aggregation_gradients() {
        let (samples, nodes, d) = (2, 5, 3);
        let nb = Neighbours::new(nodes, &[(0, 1), (1, 2), (1, 3), (3, 4)]);
        let h = rand_vec(samples * nodes * d, 6);
        let up = rand_vec(samples * nodes * 2 * d, 7);
        let loss = |h: &[f64]| {
            let mut o = vec![0.0; samples * nodes * 2 * d];
            concat_mean_forward(h, samples, nodes, d, &nb, &mut o);
            o.iter().zip(&up).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut dh = vec![0.0; h.len()];
        concat_mean_backward(&up, samples, nodes, d, &nb, &mut dh);
        check(&h, &loss, &dh, "concat + mean aggregation");
    }

    #[test]
    fn gaussian_gradients() {
        let (rows, k) = (4, 3);
        let mean = rand_vec(rows * k, 8);
        let ls: Vec<f64> = rand_vec(k, 9).iter().map(|v| 0.5 * v).collect();
        let act = rand_vec(rows * k, 10);
        let w = rand_vec(rows, 11);
        let lp = |mean: &[f64], ls: &[f64]| {
            let mut o = vec![0.0; rows];
            gaussian_log_prob(mean, ls, &act, k, &mut o);
            o.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut dm = vec![0.0; rows * k];
        let mut dls = vec![0.0; k];
        gaussian_log_prob_backward(&mean, &ls, &act, k, &w, &mut dm, &mut dls);
        check(&mean, &|m| lp(m, &ls), &dm, "log-prob d mean");
        check(&ls, &|l| lp(&mean, l), &dls, "log-prob d log σ");
        let ones = vec![1.0; k];
        check(&ls, &|l| gaussian_entropy(l), &ones, "entropy d log σ");
        // And the density itself against the closed form for one dimension.
        let mut o = [0.0];
        gaussian_log_prob(&[0.3], &[0.2f64.ln()], &[0.5], 1, &mut o);
        let want = -0.5 * ((0.5 - 0.3) / 0.2f64).powi(2)
            - 0.2f64.ln()
            - 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((o[0] - want).abs() < 1e-12);
    }

    #[test]
    fn f32_and_f64_agree() {
        let (rows, i, o) = (64, 33, 17);
        let mut len = 0;
        let d = Dense::alloc(i, o, &mut len);
        let p64 = rand_vec(len, 12);
        let x64 = rand_vec(rows * i, 13);
        let p32: Vec<f32> = p64.iter().map(|&v| v as f32).collect();
        let x32: Vec<f32> = x64.iter().map(|&v| v as f32).collect();
        let mut y64 = vec![0.0; rows * o];
        let mut y32 = vec![0.0f32; rows * o];
        d.forward(&p64, &x64, rows, &mut y64);
        d.forward(&p32, &x32, rows, &mut y32);
        for (a, b) in y64.iter().zip(&y32) {
            assert!((a - *b as f64).abs() < 1e-5);
        }
    }

    /// The mean aggregation's loops against plain element loops, bit for bit: neighbour
    /// counts of 0 to 4 (powers of two: a multiply; 3: a division), a repeated edge, widths
    /// with and without a ragged tail.
    #[test]
    fn mean_aggregation_loops_match_the_plain_loops() {
        let bits = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(a, b)| a.to_bits() == b.to_bits());
        let mut rng = rand::rngs::SmallRng::seed_from_u64(9);
        let nodes = 6;
        // Node 5 alone; (1, 2) twice (a term per edge).
        let edges = [(0, 1), (1, 2), (2, 3), (0, 4), (0, 2), (1, 2)];
        let nb = Neighbours::new(nodes, &edges);
        let samples = 3;
        for d in [10usize, 16, 32, 37] {
            let h: Vec<f32> = (0..samples * nodes * d)
                .map(|_| rng.random_range(-2.0f32..2.0))
                .collect();
            let mut got = vec![0.0; samples * nodes * 2 * d];
            concat_mean_forward(&h, samples, nodes, d, &nb, &mut got);
            let mut want = vec![0.0; got.len()];
            for s in 0..samples {
                for i in 0..nodes {
                    let row = (s * nodes + i) * 2 * d;
                    for k in 0..d {
                        want[row + k] = h[(s * nodes + i) * d + k];
                        let mut a = 0.0f32;
                        for &j in &nb.of[i] {
                            a += h[(s * nodes + j) * d + k];
                        }
                        let c = nb.of[i].len();
                        want[row + d + k] = match c {
                            0 => a,
                            1 | 2 | 4 => a * (1.0 / c as f32),
                            _ => a / c as f32,
                        };
                    }
                }
            }
            assert!(bits(&got, &want), "concat_mean_forward, d = {d}");
            let dout: Vec<f32> = (0..got.len())
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let start: Vec<f32> = (0..h.len())
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let mut got = start.clone();
            concat_mean_backward(&dout, samples, nodes, d, &nb, &mut got);
            let mut want = start;
            for s in 0..samples {
                for i in 0..nodes {
                    let row = (s * nodes + i) * 2 * d;
                    for k in 0..d {
                        want[(s * nodes + i) * d + k] += dout[row + k];
                    }
                    let c = nb.of[i].len();
                    if c > 0 {
                        let inv = 1.0 / c as f32;
                        for &j in &nb.of[i] {
                            for k in 0..d {
                                want[(s * nodes + j) * d + k] += dout[row + d + k] * inv;
                            }
                        }
                    }
                }
            }
            assert!(bits(&got, &want), "concat_mean_backward, d = {d}");
        }
    }

    /// The head rows' gathers and scatters and the bias sums against plain element loops,
    /// bit for bit: robots and grounds shared by several samples, widths with and without a
    /// ragged tail.
    #[test]
    fn head_row_loops_match_the_plain_loops() {
        let bits = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(a, b)| a.to_bits() == b.to_bits());
        let mut rng = rand::rngs::SmallRng::seed_from_u64(10);
        let samples = 3;
        for d in [10usize, 16, 32, 37] {
            // The head's rows: 3 joints (nodes 1..=3 of 4), embeddings of 5 and 7 floats.
            let (joints, n4) = (3, 4);
            let p: Vec<f32> = (0..100).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let e = JointRows {
                joints,
                robot: &[2, 0, 2],
                ground: &[1, 1, 0],
                robot_emb: (4, 5),
                env_emb: (40, 7),
            };
            let w = e.width(d);
            let h: Vec<f32> = (0..samples * n4 * d)
                .map(|_| rng.random_range(-2.0f32..2.0))
                .collect();
            let h4 = &h[..];
            let mut got = vec![0.0; samples * joints * w];
            joint_rows_forward(h4, n4, d, &e, &p, &mut got);
            let mut want = Vec::new();
            for b in 0..samples {
                for k in 0..joints {
                    want.extend_from_slice(&h4[(b * n4 + k + 1) * d..(b * n4 + k + 2) * d]);
                    want.extend_from_slice(&h4[b * n4 * d..(b * n4 + 1) * d]);
                    want.extend_from_slice(&p[4 + e.robot[b] * 5..4 + e.robot[b] * 5 + 5]);
                    want.extend_from_slice(&p[40 + e.ground[b] * 7..40 + e.ground[b] * 7 + 7]);
                }
            }
            assert!(bits(&got, &want), "joint_rows_forward, d = {d}");
            let dout: Vec<f32> = (0..got.len())
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let (mut dh, mut g) = (vec![0.0f32; h4.len()], p.clone());
            joint_rows_backward(&dout, n4, d, &e, &mut dh, &mut g);
            let (mut dh2, mut g2) = (vec![0.0f32; h4.len()], p.clone());
            for b in 0..samples {
                for k in 0..joints {
                    let r = &dout[(b * joints + k) * w..(b * joints + k + 1) * w];
                    for i in 0..d {
                        dh2[(b * n4 + k + 1) * d + i] += r[i];
                    }
                    for i in 0..d {
                        dh2[b * n4 * d + i] += r[d + i];
                    }
                    for i in 0..5 {
                        g2[4 + e.robot[b] * 5 + i] += r[2 * d + i];
                    }
                    for i in 0..7 {
                        g2[40 + e.ground[b] * 7 + i] += r[2 * d + 5 + i];
                    }
                }
            }
            assert!(
                bits(&dh, &dh2) && bits(&g, &g2),
                "joint_rows_backward, d = {d}"
            );
            // Bias sums over 11 rows.
            let dy = &dout[..11 * d];
            let mut got = p[..d].to_vec();
            add_row_sums(dy, d, &mut got);
            let mut want = p[..d].to_vec();
            for r in dy.chunks_exact(d) {
                for (a, &v) in want.iter_mut().zip(r) {
                    *a += v;
                }
            }
            assert!(bits(&got, &want), "add_row_sums, d = {d}");
        }
    }
}
