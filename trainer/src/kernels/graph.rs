//! The graph network's row operations as data: a joint graph's neighbour lists, the head's
//! per-joint row description, and [`RowOp`], one call of [`super::real::Real::row_op`]
//! (its function's arguments). [`super::rows`] defines what each operation computes.

/// A graph's neighbour lists (undirected edges, in edge-list order as the runtime sums).
#[derive(Clone, Debug)]
pub struct Neighbours {
    /// Per node, its neighbours.
    pub of: Vec<Vec<usize>>,
}

impl Neighbours {
    /// From undirected edges on `nodes` nodes.
    pub fn new(nodes: usize, edges: &[(usize, usize)]) -> Self {
        let mut of = vec![Vec::new(); nodes];
        for (i, list) in of.iter_mut().enumerate() {
            for &(a, b) in edges {
                if a == i {
                    list.push(b);
                } else if b == i {
                    list.push(a);
                }
            }
        }
        Neighbours { of }
    }
}

/// The GNN head's input rows: per sample `b` and joint `k`, `[h_{k+1} ; h_0 ; e_robot ;
/// e_env]` (node 0 is the torso), the embeddings read from the parameters.
#[derive(Clone, Copy, Debug)]
pub struct JointRows<'a> {
    /// Joints per sample (nodes − 1).
    pub joints: usize,
    /// Each sample's robot.
    pub robot: &'a [usize],
    /// Each sample's ground.
    pub ground: &'a [usize],
    /// Offset of the robot embedding table in the parameters, and its width.
    pub robot_emb: (usize, usize),
    /// Offset of the ground embedding table in the parameters, and its width.
    pub env_emb: (usize, usize),
}

impl JointRows<'_> {
    /// The head input's width for node features of width `d`.
    pub fn width(&self, d: usize) -> usize {
        2 * d + self.robot_emb.1 + self.env_emb.1
    }
}

/// The layers' row gathers, scatters and sums, as one operation per call of
/// [`super::real::Real::row_op`] (so that one hook, compiled for AVX-512F once, serves them all); each
/// variant holds its function's arguments.
pub enum RowOp<'a, R> {
    /// Per node row, `[h_i ; mean of h_j over i's neighbours]` (`out` is `[rows × 2d]`).
    ConcatMeanForward {
        h: &'a [R],
        samples: usize,
        nodes: usize,
        d: usize,
        nb: &'a Neighbours,
        out: &'a mut [R],
    },
    /// Backward of `ConcatMeanForward`: into `dh` (zeroed by the caller or accumulated into).
    ConcatMeanBackward {
        dout: &'a [R],
        samples: usize,
        nodes: usize,
        d: usize,
        nb: &'a Neighbours,
        dh: &'a mut [R],
    },
    /// The head's input rows ([`JointRows`]) from node features `h` and the embeddings in `p`.
    JointRowsForward {
        h: &'a [R],
        nodes: usize,
        d: usize,
        e: &'a JointRows<'a>,
        p: &'a [R],
        out: &'a mut [R],
    },
    /// Backward of `JointRowsForward`: node parts into `dh` (zeroed by the caller), embedding parts into the gradient `g`.
    JointRowsBackward {
        dout: &'a [R],
        nodes: usize,
        d: usize,
        e: &'a JointRows<'a>,
        dh: &'a mut [R],
        g: &'a mut [R],
    },
    /// `gb[j] += Σ_r dy[r][j]` over the rows of `dy` (`width` apart), in row order.
    AddRowSums {
        dy: &'a [R],
        width: usize,
        gb: &'a mut [R],
    },
}
