//! The graph network's row gathers, scatters and sums — mean aggregation over a joint
//! graph, the head's per-joint input rows, bias sums — and their backward passes, as one
//! [`RowOp`] per call so that one hook ([`super::real::Real::row_op`]) compiled for AVX-512F
//! serves them all. Every destination row takes its terms in a fixed order, summed in
//! registers.

use super::graph::{JointRows, Neighbours, RowOp};
use super::loops::{accumulate, add_into, copy16};
use super::real::Real;

/// [`RowOp::ConcatMeanForward`]: per node row, `[h_i ; mean of h_j over i's neighbours]`.
#[inline(always)]
fn concat_mean_forward_body<R: Real>(
    h: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    out: &mut [R],
) {
    for s in 0..samples {
        for i in 0..nodes {
            let row = (s * nodes + i) * 2 * d;
            let (own, agg) = out[row..row + 2 * d].split_at_mut(d);
            copy16(own, &h[(s * nodes + i) * d..(s * nodes + i + 1) * d]);
            let list = &nb.of[i];
            let c = list.len();
            // The mean sixteen columns at a time, its sum held in registers: from zero, the
            // neighbours in list order, then scaled.
            let mean = |acc: &mut [R]| {
                if c.is_power_of_two() {
                    // x / 2ⁿ is exactly x · 2⁻ⁿ (the same real number, rounded once), and
                    // a multiplication is a fraction of a division's cost.
                    let inv = R::ONE / R::of(c as f64);
                    acc.iter_mut().for_each(|v| *v *= inv);
                } else if c > 0 {
                    let c = R::of(c as f64);
                    acc.iter_mut().for_each(|v| *v = *v / c);
                }
            };
            let mut c0 = 0;
            while c0 + 16 <= d {
                let mut acc = [R::ZERO; 16];
                for &j in list {
                    let x = &h[(s * nodes + j) * d + c0..(s * nodes + j) * d + c0 + 16];
                    for k in 0..16 {
                        acc[k] += x[k];
                    }
                }
                mean(&mut acc);
                agg[c0..c0 + 16].copy_from_slice(&acc);
                c0 += 16;
            }
            // The last columns one by one, each sum in a register (a masked vector sum
            // through memory stalled on every store-to-load forward).
            for (k, a) in agg.iter_mut().enumerate().skip(c0) {
                let mut sum = R::ZERO;
                for &j in list {
                    sum += h[(s * nodes + j) * d + k];
                }
                *a = sum;
            }
            mean(&mut agg[c0..]);
        }
    }
}

/// [`RowOp::ConcatMeanBackward`]: the mean aggregation's backward pass into `dh`.
#[inline(always)]
fn concat_mean_backward_body<R: Real>(
    dout: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    dh: &mut [R],
) {
    // Node i passes its own part to dh[i] and its mean part, scaled by 1/|N(i)|, to each
    // neighbour's: destination j takes its terms in the order of i, as a loop over i adding
    // into memory would — but summed in registers (each row's repeated read-modify-write
    // through memory waited on store forwarding: 8 µs for a paper-size chunk's round).
    let inv: Vec<R> = nb
        .of
        .iter()
        .map(|l| R::ONE / R::of(l.len() as f64))
        .collect();
    // Per destination node, its terms in order: (source node, its mean part?).
    let plan: Vec<Vec<(usize, bool)>> = (0..nodes)
        .map(|j| {
            (0..nodes)
                .flat_map(|i| {
                    let own = (i == j).then_some((i, false));
                    let mean = nb.of[i].iter().filter(|&&n| n == j).map(move |_| (i, true));
                    own.into_iter().chain(mean)
                })
                .collect()
        })
        .collect();
    for s in 0..samples {
        for (j, plan) in plan.iter().enumerate() {
            let terms = || {
                plan.iter().map(|&(i, mean)| {
                    let row = (s * nodes + i) * 2 * d;
                    if mean {
                        (&dout[row + d..row + 2 * d], Some(inv[i]))
                    } else {
                        (&dout[row..row + d], None)
                    }
                })
            };
            accumulate(&mut dh[(s * nodes + j) * d..(s * nodes + j + 1) * d], terms);
        }
    }
}

/// [`RowOp::JointRowsForward`]: the head's input rows ([`JointRows`]).
#[inline(always)]
fn joint_rows_forward_body<R: Real>(
    h: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    p: &[R],
    out: &mut [R],
) {
    let (j, width) = (e.joints, e.width(d));
    let ((ra, re), (ea, ee)) = (e.robot_emb, e.env_emb);
    for (b, (&robot, &ground)) in e.robot.iter().zip(e.ground).enumerate() {
        for k in 0..j {
            let r = &mut out[(b * j + k) * width..(b * j + k + 1) * width];
            copy16(
                &mut r[..d],
                &h[(b * nodes + k + 1) * d..(b * nodes + k + 2) * d],
            );
            copy16(&mut r[d..2 * d], &h[(b * nodes) * d..(b * nodes + 1) * d]);
            copy16(
                &mut r[2 * d..2 * d + re],
                &p[ra + robot * re..ra + (robot + 1) * re],
            );
            copy16(
                &mut r[2 * d + re..],
                &p[ea + ground * ee..ea + (ground + 1) * ee],
            );
        }
    }
}

/// [`RowOp::JointRowsBackward`]: the head rows' backward pass into `dh` and the embeddings' gradient.
#[inline(always)]
fn joint_rows_backward_body<R: Real>(
    dout: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    dh: &mut [R],
    g: &mut [R],
) {
    // Every destination row takes its terms in row order (sample, then joint), summed in
    // registers ([`accumulate`]): a joint's node row one term, the torso's one per joint,
    // an embedding row one per joint of every sample of its robot (or ground).
    let (j, width) = (e.joints, e.width(d));
    let ((ra, re), (ea, ee)) = (e.robot_emb, e.env_emb);
    let part = |b: usize, k: usize, at: usize, len: usize| {
        let row = (b * j + k) * width;
        &dout[row + at..row + at + len]
    };
    let samples = e.robot.len();
    for b in 0..samples {
        for k in 0..j {
            let dst = &mut dh[(b * nodes + k + 1) * d..(b * nodes + k + 2) * d];
            accumulate(dst, || std::iter::once((part(b, k, 0, d), None)));
        }
        let torso = &mut dh[(b * nodes) * d..(b * nodes + 1) * d];
        accumulate(torso, || (0..j).map(move |k| (part(b, k, d, d), None)));
    }
    // Each table row once, at its first sample.
    for (table, at, width, first) in [(e.robot, ra, re, 2 * d), (e.ground, ea, ee, 2 * d + re)] {
        for b in 0..samples {
            let row = table[b];
            if table[..b].contains(&row) {
                continue;
            }
            let terms = || {
                (b..samples)
                    .filter(move |&b2| table[b2] == row)
                    .flat_map(move |b2| (0..j).map(move |k| (part(b2, k, first, width), None)))
            };
            accumulate(&mut g[at + row * width..at + (row + 1) * width], terms);
        }
    }
}

/// [`Real::row_op`]'s one definition, compiled per vector width.
#[inline(always)]
pub fn row_op_body<R: Real>(op: RowOp<'_, R>) {
    match op {
        RowOp::ConcatMeanForward {
            h,
            samples,
            nodes,
            d,
            nb,
            out,
        } => concat_mean_forward_body(h, samples, nodes, d, nb, out),
        RowOp::ConcatMeanBackward {
            dout,
            samples,
            nodes,
            d,
            nb,
            dh,
        } => concat_mean_backward_body(dout, samples, nodes, d, nb, dh),
        RowOp::JointRowsForward {
            h,
            nodes,
            d,
            e,
            p,
            out,
        } => joint_rows_forward_body(h, nodes, d, e, p, out),
        RowOp::JointRowsBackward {
            dout,
            nodes,
            d,
            e,
            dh,
            g,
        } => joint_rows_backward_body(dout, nodes, d, e, dh, g),
        RowOp::AddRowSums { dy, width, gb } => add_row_sums_body(dy, width, gb),
    }
}

/// [`RowOp::AddRowSums`]: `gb[j] += Σ_r dy[r][j]`, rows in order.
#[inline(always)]
fn add_row_sums_body<R: Real>(dy: &[R], width: usize, gb: &mut [R]) {
    // Sixteen columns at a time, their sums held in registers across the rows (summed
    // through memory, each row's add waits on the previous row's store).
    let mut c0 = 0;
    while c0 + 16 <= width {
        let mut acc = [R::ZERO; 16];
        acc.copy_from_slice(&gb[c0..c0 + 16]);
        for r in dy.chunks_exact(width) {
            let x = &r[c0..c0 + 16];
            for k in 0..16 {
                acc[k] += x[k];
            }
        }
        gb[c0..c0 + 16].copy_from_slice(&acc);
        c0 += 16;
    }
    if c0 < width {
        for r in dy.chunks_exact(width) {
            add_into(&mut gb[c0..], &r[c0..]);
        }
    }
}
