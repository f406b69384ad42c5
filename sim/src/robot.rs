//! Robot descriptions: plain data for a planar articulated robot.
//!
//! This module owns what a robot *is* (bodies, capsule geoms, hinge joints, motors) and the
//! quantities derived from it (masses, inertias, the joint graph). It knows nothing of
//! rapier: `world` builds the physics from a [`RobotDesc`]. Everything is stated in the
//! MuJoCo convention of the reference models, in the x–z plane at the reset pose (all joint
//! angles zero): x forward, z up, angles about the y axis.
//!
//! Angles follow MuJoCo: a hinge with axis `(0, s, 0)` has its angle measured about `s·y`,
//! where a positive rotation about `+y` turns `+x` towards `−z`.

use crate::soft::SoftConstraint;
use std::f64::consts::PI;

/// A capsule geom: a segment with a radius, in world coordinates at the reset pose.
#[derive(Clone, Debug, PartialEq)]
pub struct CapsuleDesc {
    /// One end of the segment, `[x, z]` in metres.
    pub from: [f64; 2],
    /// The other end of the segment, `[x, z]` in metres.
    pub to: [f64; 2],
    /// Radius in metres.
    pub radius: f64,
    /// Sliding friction coefficient of this geom (combined with the ground's, see `ground`).
    pub friction: f64,
    /// Material density in kg/m³ (MuJoCo's default is 1000).
    pub density: f64,
    /// MuJoCo `contype` bits: two geoms touch if `contype₁ & conaffinity₂` or
    /// `contype₂ & conaffinity₁` is non-zero (the ground has both set to 1).
    pub contype: u32,
    /// MuJoCo `conaffinity` bits (see `contype`).
    pub conaffinity: u32,
}

impl CapsuleDesc {
    /// Length of the cylindrical part (the segment), in metres.
    pub fn segment_length(&self) -> f64 {
        let dx = self.to[0] - self.from[0];
        let dz = self.to[1] - self.from[1];
        (dx * dx + dz * dz).sqrt()
    }

    /// Midpoint of the segment: the capsule's centre of mass.
    pub fn center(&self) -> [f64; 2] {
        [
            0.5 * (self.from[0] + self.to[0]),
            0.5 * (self.from[1] + self.to[1]),
        ]
    }

    /// Mass and moment of inertia about the y axis through the centre, of the solid 3-D
    /// capsule at `density` (kg/m³) — what MuJoCo computes with `inertiafromgeom`.
    pub fn mass_inertia(&self, density: f64) -> (f64, f64) {
        let r = self.radius;
        let l = self.segment_length();
        let m_cyl = density * PI * r * r * l;
        let m_sph = density * 4.0 / 3.0 * PI * r * r * r;
        // The y axis is perpendicular to the capsule's own axis (which lies in x–z), so this
        // is the transverse moment: cylinder plus two hemispheres shifted by the parallel-axis rule.
        let i_cyl = m_cyl * (l * l / 12.0 + r * r / 4.0);
        let i_sph = m_sph * (2.0 * r * r / 5.0 + l * l / 4.0 + 3.0 * l * r / 8.0);
        (m_cyl + m_sph, i_cyl + i_sph)
    }
}

/// A torque-driven hinge joint between a body and its parent.
#[derive(Clone, Debug, PartialEq)]
pub struct JointDesc {
    /// Joint name (unique in the robot).
    pub name: String,
    /// Hinge position, `[x, z]` in world coordinates at the reset pose.
    pub anchor: [f64; 2],
    /// Sign of the hinge axis along y: `+1.0` for `(0, 1, 0)`, `−1.0` for `(0, −1, 0)`.
    pub axis_y: f64,
    /// Angle limits `[low, high]` in radians, or `None` for an unlimited hinge.
    pub range: Option<[f64; 2]>,
    /// Viscous damping, N·m·s/rad.
    pub damping: f64,
    /// Rotor inertia added to the joint's diagonal of the mass matrix, kg·m².
    pub armature: f64,
    /// Spring stiffness towards the reset angle, N·m/rad (0 for none).
    pub stiffness: f64,
    /// Motor gear: torque = gear × action, N·m.
    pub gear: f64,
    /// Admissible action range `[low, high]` (MuJoCo's `ctrlrange`).
    pub ctrl_range: [f64; 2],
    /// Softness of the limit (MuJoCo's `solreflimit` and `solimplimit`).
    pub limit_softness: SoftConstraint,
}

/// One rigid body: its geoms and the joint that attaches it to its parent.
#[derive(Clone, Debug, PartialEq)]
pub struct BodyDesc {
    /// Body name (unique in the robot).
    pub name: String,
    /// Index of the parent body in [`RobotDesc::bodies`]; `None` only for the root (torso).
    pub parent: Option<usize>,
    /// The joint to the parent; `None` only for the root, which moves freely in the plane.
    pub joint: Option<JointDesc>,
    /// The body's geoms (at least one).
    pub geoms: Vec<CapsuleDesc>,
    /// Multiplies the density-derived mass and inertia (robot variants scale masses this way).
    pub mass_scale: f64,
}

impl BodyDesc {
    /// Moves the body's geoms and hinge by `(dx, dz)`.
    pub fn translate(&mut self, dx: f64, dz: f64) {
        for g in &mut self.geoms {
            for p in [&mut g.from, &mut g.to] {
                p[0] += dx;
                p[1] += dz;
            }
        }
        if let Some(j) = &mut self.joint {
            j.anchor[0] += dx;
            j.anchor[1] += dz;
        }
    }
}

/// Mass properties of one body, in world coordinates at the reset pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MassProps {
    /// Mass in kg.
    pub mass: f64,
    /// Centre of mass `[x, z]`.
    pub com: [f64; 2],
    /// Moment of inertia about the y axis through the centre of mass, kg·m².
    pub inertia: f64,
}

/// A robot's graph: what the GNN sees of its structure.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotGraph {
    /// Node kinds; node 0 is the torso, node `k + 1` hinge `k`.
    pub nodes: Vec<strider_runtime::graph::NodeKind>,
    /// Undirected tree edges `(parent node, child node)`.
    pub edges: Vec<(usize, usize)>,
    /// Per node, the flat-observation index of each slot (`None` = zero).
    pub slots: Vec<[Option<usize>; strider_runtime::graph::NODE_OBS_DIM]>,
}

/// Which Gymnasium v5 environment's episode rules a robot follows ([`crate::env::EnvConfig::of`]):
/// the skeleton it was built from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Skeleton {
    /// Hopper-v5 (and any robot of no known skeleton).
    #[default]
    Hopper,
    /// Walker2d-v5.
    Walker2d,
    /// HalfCheetah-v5.
    HalfCheetah,
}

impl Skeleton {
    /// The skeleton of an MJCF `<mujoco model="…">` name: Gymnasium's `hopper`, `walker2d`
    /// and `cheetah` (or `half_cheetah`); any other name follows the Hopper's rules.
    pub fn of_model(model: &str) -> Skeleton {
        match model {
            "walker2d" | "walker2d_v5" => Skeleton::Walker2d,
            "cheetah" | "half_cheetah" => Skeleton::HalfCheetah,
            _ => Skeleton::Hopper,
        }
    }

    /// The model's `opt.timestep` and integrator in Gymnasium's v5 files: 2 ms RK4 for
    /// the Hopper and Walker2d, 10 ms (semi-implicit) Euler for HalfCheetah.
    pub fn physics(self) -> (f64, crate::world::Integrator) {
        use crate::world::Integrator;
        match self {
            Skeleton::Hopper | Skeleton::Walker2d => (crate::world::PHYSICS_DT, Integrator::Rk4),
            Skeleton::HalfCheetah => (0.01, Integrator::Euler),
        }
    }

    /// The lowercase name (`hopper`, `walker2d`, `half-cheetah`).
    pub fn as_str(self) -> &'static str {
        match self {
            Skeleton::Hopper => "hopper",
            Skeleton::Walker2d => "walker2d",
            Skeleton::HalfCheetah => "half-cheetah",
        }
    }
}

/// A planar articulated robot: a tree of bodies rooted at the torso.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotDesc {
    /// Robot name (stable: task names and embeddings refer to it).
    pub name: String,
    /// Bodies in tree order: `bodies[0]` is the root and every parent precedes its children.
    pub bodies: Vec<BodyDesc>,
    /// The root body's frame origin `[x, z]` at reset: the point whose motion `qpos[0..2]`
    /// and `qvel[0..2]` report.
    pub origin: [f64; 2],
    /// `qpos[0..2]` at reset (MuJoCo's slide-joint `ref`; the Hopper's is `[0, 1.25]`).
    pub root_ref: [f64; 2],
    /// The episode rules it follows.
    pub skeleton: Skeleton,
}

/// Why a robot description is not usable.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RobotError {
    /// The robot has no bodies.
    #[error("robot `{0}` has no bodies")]
    Empty(String),
    /// A structural rule is broken; the message says which.
    #[error("robot `{robot}`, body `{body}`: {what}")]
    Invalid {
        /// Robot name.
        robot: String,
        /// Offending body.
        body: String,
        /// What is wrong.
        what: String,
    },
}

impl RobotDesc {
    /// Checks the structural rules the simulator relies on.
    pub fn validate(&self) -> Result<(), RobotError> {
        if self.bodies.is_empty() {
            return Err(RobotError::Empty(self.name.clone()));
        }
        let max = strider_runtime::graph::MAX_NODES;
        if self.bodies.len() > max {
            return Err(RobotError::Invalid {
                robot: self.name.clone(),
                body: self.bodies[max].name.clone(),
                what: format!("a robot has at most {max} bodies (the runtime's graph capacity)"),
            });
        }
        let bad = |body: &BodyDesc, what: String| RobotError::Invalid {
            robot: self.name.clone(),
            body: body.name.clone(),
            what,
        };
        for (i, b) in self.bodies.iter().enumerate() {
            match (i, b.parent, &b.joint) {
                (0, None, None) => {}
                (0, _, _) => {
                    return Err(bad(b, "the root body has neither parent nor joint".into()))
                }
                (_, Some(p), Some(_)) if p < i => {}
                (_, Some(_), Some(_)) => {
                    return Err(bad(b, "its parent must come before it".into()))
                }
                _ => {
                    return Err(bad(
                        b,
                        "every non-root body needs a parent and a hinge".into(),
                    ))
                }
            }
            if b.geoms.is_empty() {
                return Err(bad(b, "has no geom".into()));
            }
            if !(b.mass_scale.is_finite() && b.mass_scale > 0.0) {
                return Err(bad(
                    b,
                    format!("mass scale {} must be positive", b.mass_scale),
                ));
            }
            for g in &b.geoms {
                let finite = g.from.iter().chain(&g.to).all(|v| v.is_finite());
                if !(finite && g.radius.is_finite() && g.radius > 0.0) {
                    return Err(bad(
                        b,
                        "geom with a non-finite point or non-positive radius".into(),
                    ));
                }
                if !(g.density.is_finite() && g.density > 0.0) {
                    return Err(bad(b, format!("density {} must be positive", g.density)));
                }
                if !(g.friction.is_finite() && g.friction >= 0.0) {
                    return Err(bad(b, format!("friction {} must be ≥ 0", g.friction)));
                }
            }
            if let Some(j) = &b.joint {
                let ok = j.anchor.iter().all(|v| v.is_finite())
                    && j.axis_y.abs() == 1.0
                    && j.damping >= 0.0
                    && j.armature >= 0.0
                    && j.stiffness >= 0.0
                    && j.gear.is_finite()
                    && j.ctrl_range[0] < j.ctrl_range[1];
                if !ok {
                    return Err(bad(
                        b,
                        format!("joint `{}` has an invalid anchor, axis, damping, armature, gear or ctrl range", j.name),
                    ));
                }
                if let Some([lo, hi]) = j.range {
                    if !(lo <= 0.0 && 0.0 <= hi && lo < hi) {
                        return Err(bad(
                            b,
                            format!(
                                "joint `{}` range [{lo}, {hi}] must contain the reset angle 0",
                                j.name
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The actuated joints in body order (body `k + 1` carries joint `k`).
    pub fn joints(&self) -> impl Iterator<Item = &JointDesc> {
        self.bodies.iter().filter_map(|b| b.joint.as_ref())
    }

    /// Number of actuated joints, i.e. the action dimension.
    pub fn num_joints(&self) -> usize {
        self.bodies.len().saturating_sub(1)
    }

    /// Mass properties of each body, in world coordinates at the reset pose.
    pub fn mass_props(&self) -> Vec<MassProps> {
        self.bodies
            .iter()
            .map(|b| {
                let mut mass = 0.0;
                let mut mx = [0.0; 2];
                let parts: Vec<(f64, f64, [f64; 2])> = b
                    .geoms
                    .iter()
                    .map(|g| {
                        let (m, i) = g.mass_inertia(g.density * b.mass_scale);
                        (m, i, g.center())
                    })
                    .collect();
                for (m, _, c) in &parts {
                    mass += m;
                    mx[0] += m * c[0];
                    mx[1] += m * c[1];
                }
                let com = [mx[0] / mass, mx[1] / mass];
                let inertia = parts
                    .iter()
                    .map(|(m, i, c)| {
                        let d2 = (c[0] - com[0]).powi(2) + (c[1] - com[1]).powi(2);
                        i + m * d2
                    })
                    .sum();
                MassProps { mass, com, inertia }
            })
            .collect()
    }

    /// Total mass in kg.
    pub fn total_mass(&self) -> f64 {
        self.mass_props().iter().map(|m| m.mass).sum()
    }

    /// Lowest point of any geom at the reset pose (z of the lowest capsule surface).
    pub fn lowest_point(&self) -> f64 {
        self.bodies
            .iter()
            .flat_map(|b| &b.geoms)
            .map(|g| g.from[1].min(g.to[1]) - g.radius)
            .fold(f64::INFINITY, f64::min)
    }

    /// The robot's joint graph in the runtime's terms: node 0 is the torso, node `k + 1` the
    /// joint of body `k + 1`; edges follow the kinematic tree (a joint is linked to the joint
    /// of its parent body, or to the torso when its parent is the root).
    pub fn graph_edges(&self) -> Vec<(usize, usize)> {
        self.bodies
            .iter()
            .enumerate()
            .skip(1)
            .filter_map(|(i, b)| b.parent.map(|p| (p, i)))
            .collect()
    }

    /// The robot's graph in the runtime's layout ([`strider_runtime::graph`]): node kinds,
    /// tree edges, and which flat-observation index fills each node's slots.
    pub fn graph(&self) -> RobotGraph {
        use strider_runtime::graph::{node_slots, NodeKind};
        let joints = self.num_joints();
        RobotGraph {
            nodes: (0..=joints)
                .map(|n| {
                    if n == 0 {
                        NodeKind::Torso
                    } else {
                        NodeKind::Joint
                    }
                })
                .collect(),
            edges: self.graph_edges(),
            slots: (0..=joints)
                .map(|n| {
                    node_slots(joints, n).unwrap_or([None; strider_runtime::graph::NODE_OBS_DIM])
                })
                .collect(),
        }
    }

    /// Moves the whole robot by `(dx, dz)` (the root's `qpos` at reset moves with it).
    pub fn translate(&mut self, dx: f64, dz: f64) {
        self.origin[0] += dx;
        self.origin[1] += dz;
        self.root_ref[0] += dx;
        self.root_ref[1] += dz;
        for b in &mut self.bodies {
            b.translate(dx, dz);
        }
    }
}
