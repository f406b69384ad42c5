//! Robot families, ground families and the task pool, as TOML files.
//!
//! Owns the file formats (documented in `sim/FORMATS.md`) and how a variant is derived from
//! its base robot; owns no physics. A robot family is a base robot (inline, or an MJCF file)
//! plus named variants that override per-link length, radius and mass scale and per-joint
//! range, damping, armature and gear. A ground family lists grounds. The pool file names the
//! two families, the grounds of the pool and the task splits.

use crate::ground::{GroundDesc, GroundFile, Surface, TerrainSegment};
use crate::robot::{BodyDesc, CapsuleDesc, JointDesc, RobotDesc, Skeleton};
use crate::soft::SoftConstraint;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A family, ground or pool file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum FamilyError {
    /// The file could not be read.
    #[error("{file}: cannot read: {error}")]
    Io {
        /// The file.
        file: String,
        /// Why (in the message, so not also the error's source: printed once).
        error: std::io::Error,
    },
    /// Malformed TOML or a missing/unknown field (the message names line and field).
    #[error("{file}: {message}")]
    Toml {
        /// The file.
        file: String,
        /// The parser's message, with line, column and field.
        message: String,
    },
    /// A value is wrong.
    #[error("{file}: {message}")]
    Invalid {
        /// The file.
        file: String,
        /// What is wrong, naming the entry and field.
        message: String,
    },
    /// The MJCF base could not be imported.
    #[error(transparent)]
    Mjcf(#[from] crate::mjcf::MjcfError),
}

fn read(path: &Path) -> Result<String, FamilyError> {
    crate::data::read_to_string(path).map_err(|error| FamilyError::Io {
        file: path.display().to_string(),
        error,
    })
}

fn parse<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, FamilyError> {
    toml::from_str(text).map_err(|e| FamilyError::Toml {
        file: path.display().to_string(),
        message: e.to_string().trim_end().to_owned(),
    })
}

fn default_density() -> f64 {
    1000.0
}
fn default_one() -> u32 {
    1
}
fn default_ctrl() -> [f64; 2] {
    [-1.0, 1.0]
}
fn default_friction() -> f64 {
    1.0
}

/// A capsule in a robot file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeomFile {
    /// One end `[x, z]`, metres, at the reset pose.
    pub from: [f64; 2],
    /// Other end `[x, z]`.
    pub to: [f64; 2],
    /// Radius, metres.
    pub radius: f64,
    /// Friction coefficient (default 1).
    #[serde(default = "default_friction")]
    pub friction: f64,
    /// Density, kg/m³ (default 1000).
    #[serde(default = "default_density")]
    pub density: f64,
    /// MuJoCo contype (default 1).
    #[serde(default = "default_one")]
    pub contype: u32,
    /// MuJoCo conaffinity (default 1).
    #[serde(default = "default_one")]
    pub conaffinity: u32,
}

/// A hinge in a robot file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointFile {
    /// Name.
    pub name: String,
    /// Hinge position `[x, z]` at the reset pose.
    pub anchor: [f64; 2],
    /// Axis sign along y (+1 or −1).
    pub axis_y: f64,
    /// Limits in degrees; absent = unlimited.
    #[serde(default)]
    pub range_deg: Option<[f64; 2]>,
    /// Damping, N·m·s/rad.
    #[serde(default)]
    pub damping: f64,
    /// Armature, kg·m².
    #[serde(default)]
    pub armature: f64,
    /// Spring stiffness to the reset angle, N·m/rad.
    #[serde(default)]
    pub stiffness: f64,
    /// Motor gear, N·m per unit action.
    pub gear: f64,
    /// Action range (default [−1, 1]).
    #[serde(default = "default_ctrl")]
    pub ctrl_range: [f64; 2],
}

/// A body in a robot file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyFile {
    /// Name.
    pub name: String,
    /// Parent body's name; absent only for the root (the first body).
    #[serde(default)]
    pub parent: Option<String>,
    /// The hinge to the parent; absent only for the root.
    #[serde(default)]
    pub joint: Option<JointFile>,
    /// Capsules.
    pub geoms: Vec<GeomFile>,
}

/// A full robot in a file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotFile {
    /// The root's frame origin `[x, z]` at reset.
    pub origin: [f64; 2],
    /// `qpos[0..2]` at reset (default: `origin`).
    #[serde(default)]
    pub root_ref: Option<[f64; 2]>,
    /// Bodies, parents first.
    pub bodies: Vec<BodyFile>,
    /// The episode rules it follows: `hopper` (the default), `walker2d` or `half-cheetah`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skeleton: Option<Skeleton>,
}

/// Where a family's base robot comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseFile {
    /// An MJCF file, relative to the family file.
    #[serde(default)]
    pub mjcf: Option<PathBuf>,
    /// Or the robot inline.
    #[serde(default)]
    pub robot: Option<RobotFile>,
}

/// Overrides of one link.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkOverride {
    /// Segment length of the body's first capsule, metres (stretched along its axis about
    /// the body's hinge; children move with it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub length: Option<f64>,
    /// Radius of every capsule of the body.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f64>,
    /// Multiplies the body's mass and inertia.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass_scale: Option<f64>,
}

/// Overrides of one joint.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointOverride {
    /// Limits in degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_deg: Option<[f64; 2]>,
    /// Damping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damping: Option<f64>,
    /// Armature.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub armature: Option<f64>,
    /// Gear.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gear: Option<f64>,
}

/// One variant of a family.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantFile {
    /// Stable name.
    pub name: String,
    /// Stable id (the index of its embedding).
    pub id: u32,
    /// Per-link overrides, by body name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub links: BTreeMap<String, LinkOverride>,
    /// Per-joint overrides, by joint name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub joints: BTreeMap<String, JointOverride>,
}

/// How the variants were sampled (recorded so the file can be regenerated).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingFile {
    /// RNG seed.
    pub seed: u64,
    /// Per body: `[mean, half-width]` of the uniform segment length.
    pub length: BTreeMap<String, [f64; 2]>,
    /// `[low, high]` of the uniform per-link mass scale.
    pub mass_scale: [f64; 2],
    /// Whether variant 0 is the unmodified base robot.
    pub keep_base_as_first: bool,
}

/// A robot family file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotFamilyFile {
    /// Family name.
    pub family: String,
    /// The base robot.
    pub base: BaseFile,
    /// How the variants were sampled, if they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sampling: Option<SamplingFile>,
    /// The variants.
    #[serde(rename = "robot")]
    pub robots: Vec<VariantFile>,
}

/// A loaded robot family.
#[derive(Clone, Debug)]
pub struct RobotFamily {
    /// Family name.
    pub name: String,
    /// The base robot.
    pub base: RobotDesc,
    /// `(id, robot)` of each variant, in file order.
    pub robots: Vec<(u32, RobotDesc)>,
    /// The file as parsed.
    pub file: RobotFamilyFile,
}

impl RobotFile {
    /// Converts to a description, checking references; `at` names the source in errors.
    pub fn to_desc(&self, name: &str, at: &str) -> Result<RobotDesc, String> {
        let mut index = BTreeMap::new();
        let mut bodies = Vec::new();
        for (i, b) in self.bodies.iter().enumerate() {
            let parent = match &b.parent {
                None => None,
                Some(p) => Some(*index.get(p.as_str()).ok_or_else(|| {
                    format!(
                        "{at}: body `{}`: parent `{p}` is not defined before it",
                        b.name
                    )
                })?),
            };
            if index.insert(b.name.as_str(), i).is_some() {
                return Err(format!("{at}: body name `{}` is used twice", b.name));
            }
            bodies.push(BodyDesc {
                name: b.name.clone(),
                parent,
                joint: b.joint.as_ref().map(|j| JointDesc {
                    name: j.name.clone(),
                    anchor: j.anchor,
                    axis_y: j.axis_y,
                    range: j.range_deg.map(|[a, b]| [a.to_radians(), b.to_radians()]),
                    damping: j.damping,
                    armature: j.armature,
                    stiffness: j.stiffness,
                    gear: j.gear,
                    ctrl_range: j.ctrl_range,
                    limit_softness: SoftConstraint::LIMIT_DEFAULT,
                }),
                geoms: b
                    .geoms
                    .iter()
                    .map(|g| CapsuleDesc {
                        from: g.from,
                        to: g.to,
                        radius: g.radius,
                        friction: g.friction,
                        density: g.density,
                        contype: g.contype,
                        conaffinity: g.conaffinity,
                    })
                    .collect(),
                mass_scale: 1.0,
            });
        }
        let robot = RobotDesc {
            name: name.to_owned(),
            bodies,
            origin: self.origin,
            root_ref: self.root_ref.unwrap_or(self.origin),
            skeleton: self.skeleton.unwrap_or_default(),
        };
        robot.validate().map_err(|e| format!("{at}: {e}"))?;
        Ok(robot)
    }
}

impl RobotDesc {
    /// The robot as an inline robot file (inverse of [`RobotFile::to_desc`]).
    pub fn to_file(&self) -> RobotFile {
        RobotFile {
            origin: self.origin,
            root_ref: Some(self.root_ref),
            skeleton: (self.skeleton != Skeleton::Hopper).then_some(self.skeleton),
            bodies: self
                .bodies
                .iter()
                .map(|b| BodyFile {
                    name: b.name.clone(),
                    parent: b.parent.map(|p| self.bodies[p].name.clone()),
                    joint: b.joint.as_ref().map(|j| JointFile {
                        name: j.name.clone(),
                        anchor: j.anchor,
                        axis_y: j.axis_y,
                        range_deg: j.range.map(|[a, b]| [a.to_degrees(), b.to_degrees()]),
                        damping: j.damping,
                        armature: j.armature,
                        stiffness: j.stiffness,
                        gear: j.gear,
                        ctrl_range: j.ctrl_range,
                    }),
                    geoms: b
                        .geoms
                        .iter()
                        .map(|g| GeomFile {
                            from: g.from,
                            to: g.to,
                            radius: g.radius,
                            friction: g.friction,
                            density: g.density,
                            contype: g.contype,
                            conaffinity: g.conaffinity,
                        })
                        .collect(),
                })
                .collect(),
        }
    }

    /// Indices of all bodies below body `i` (not including `i`).
    fn descendants(&self, i: usize) -> Vec<usize> {
        let mut below = vec![false; self.bodies.len()];
        for (k, b) in self.bodies.iter().enumerate() {
            if let Some(p) = b.parent {
                if p == i || below[p] {
                    below[k] = true;
                }
            }
        }
        (0..self.bodies.len()).filter(|&k| below[k]).collect()
    }

    /// Stretches body `i`'s first capsule to segment length `len` along its own axis, about
    /// the body's hinge (the root: about the end nearest its first child's hinge); geoms of
    /// the body stretch with it, and each child subtree moves with its hinge.
    pub fn set_link_length(&mut self, i: usize, len: f64) -> Result<(), String> {
        let Some(b) = self.bodies.get(i) else {
            return Err(format!("no body {i}"));
        };
        let g = &b.geoms[0];
        let old = g.segment_length();
        if !(len.is_finite() && len > 0.0) || old <= 0.0 {
            return Err(format!("body `{}`: length must be positive", b.name));
        }
        let axis = [(g.to[0] - g.from[0]) / old, (g.to[1] - g.from[1]) / old];
        let children: Vec<usize> = (0..self.bodies.len())
            .filter(|&k| self.bodies[k].parent == Some(i))
            .collect();
        let pivot = match &b.joint {
            Some(j) => j.anchor,
            None => {
                let near = children
                    .first()
                    .and_then(|&c| self.bodies[c].joint.as_ref())
                    .map(|j| j.anchor)
                    .unwrap_or(g.center());
                let d = |p: [f64; 2]| (p[0] - near[0]).hypot(p[1] - near[1]);
                if d(g.from) <= d(g.to) {
                    g.from
                } else {
                    g.to
                }
            }
        };
        let s = len / old;
        let map = |p: [f64; 2]| {
            let along = (p[0] - pivot[0]) * axis[0] + (p[1] - pivot[1]) * axis[1];
            [
                p[0] + (s - 1.0) * along * axis[0],
                p[1] + (s - 1.0) * along * axis[1],
            ]
        };
        for g in &mut self.bodies[i].geoms {
            g.from = map(g.from);
            g.to = map(g.to);
        }
        for c in children {
            let Some(anchor) = self.bodies[c].joint.as_ref().map(|j| j.anchor) else {
                continue;
            };
            let moved = map(anchor);
            let (dx, dz) = (moved[0] - anchor[0], moved[1] - anchor[1]);
            let mut subtree = self.descendants(c);
            subtree.push(c);
            for k in subtree {
                self.bodies[k].translate(dx, dz);
            }
        }
        Ok(())
    }

    /// Applies a variant's overrides, then moves the robot vertically so that its lowest
    /// point keeps the base robot's clearance above the ground at reset.
    pub fn apply_variant(&self, v: &VariantFile) -> Result<RobotDesc, String> {
        let mut r = self.clone();
        r.name = v.name.clone();
        let body_index = |r: &RobotDesc, name: &str| {
            r.bodies
                .iter()
                .position(|b| b.name == name)
                .ok_or_else(|| format!("robot `{}`: no link named `{name}`", v.name))
        };
        for (name, o) in &v.links {
            let i = body_index(&r, name)?;
            if let Some(len) = o.length {
                r.set_link_length(i, len)
                    .map_err(|e| format!("robot `{}`: {e}", v.name))?;
            }
            if let Some(rad) = o.radius {
                r.bodies[i].geoms.iter_mut().for_each(|g| g.radius = rad);
            }
            if let Some(m) = o.mass_scale {
                r.bodies[i].mass_scale *= m;
            }
        }
        for (name, o) in &v.joints {
            let Some(j) = r
                .bodies
                .iter_mut()
                .filter_map(|b| b.joint.as_mut())
                .find(|j| &j.name == name)
            else {
                return Err(format!("robot `{}`: no joint named `{name}`", v.name));
            };
            if let Some([a, b]) = o.range_deg {
                j.range = Some([a.to_radians(), b.to_radians()]);
            }
            if let Some(x) = o.damping {
                j.damping = x;
            }
            if let Some(x) = o.armature {
                j.armature = x;
            }
            if let Some(x) = o.gear {
                j.gear = x;
            }
        }
        let dz = self.lowest_point() - r.lowest_point();
        r.translate(0.0, dz);
        r.validate().map_err(|e| e.to_string())?;
        Ok(r)
    }
}

/// HCP-style sampling ranges for Hopper variants (taochenshh/hcp): full segment lengths
/// torso 0.4 ± 0.1, thigh 0.45 ± 0.1, leg 0.5 ± 0.15, foot 0.39 ± 0.1; masses × [0.5, 1.5].
pub fn hcp_hopper_sampling(seed: u64) -> SamplingFile {
    let mut length = BTreeMap::new();
    length.insert("torso".to_owned(), [0.4, 0.1]);
    length.insert("thigh".to_owned(), [0.45, 0.1]);
    length.insert("leg".to_owned(), [0.5, 0.15]);
    length.insert("foot".to_owned(), [0.39, 0.1]);
    SamplingFile {
        seed,
        length,
        mass_scale: [0.5, 1.5],
        keep_base_as_first: true,
    }
}

/// HCP-style sampling ranges for any skeleton: each body's segment length uniform within
/// `spread` (a fraction, 0.25 for ± 25 %) of the base robot's, masses × [0.5, 1.5] — the
/// Hopper's HCP ranges are ± 22–30 % of its segments.
pub fn relative_sampling(base: &RobotDesc, spread: f64, seed: u64) -> SamplingFile {
    let round = |x: f64| (x * 1e4).round() / 1e4;
    let length = base
        .bodies
        .iter()
        .filter_map(|b| {
            let len = b.geoms.first()?.segment_length();
            (len > 0.0).then(|| (b.name.clone(), [round(len), round(spread * len)]))
        })
        .collect();
    SamplingFile {
        seed,
        length,
        mass_scale: [0.5, 1.5],
        keep_base_as_first: true,
    }
}

/// Samples `count` variants named `{prefix}-{NN}`; values are rounded to 4 decimals so the
/// file reads well and round-trips exactly.
pub fn sample_variants(sampling: &SamplingFile, prefix: &str, count: usize) -> Vec<VariantFile> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::SmallRng::seed_from_u64(sampling.seed);
    let round = |x: f64| (x * 1e4).round() / 1e4;
    (0..count)
        .map(|i| {
            let mut links = BTreeMap::new();
            if !(i == 0 && sampling.keep_base_as_first) {
                for (name, [mean, half]) in &sampling.length {
                    let [lo, hi] = sampling.mass_scale;
                    links.insert(
                        name.clone(),
                        LinkOverride {
                            length: Some(round(rng.random_range(mean - half..=mean + half))),
                            radius: None,
                            mass_scale: Some(round(rng.random_range(lo..=hi))),
                        },
                    );
                }
            }
            VariantFile {
                name: format!("{prefix}-{i:02}"),
                id: i as u32,
                links,
                joints: BTreeMap::new(),
            }
        })
        .collect()
}

impl RobotFamily {
    /// Loads a robot family file (an MJCF base is resolved relative to it).
    pub fn load(path: &Path) -> Result<RobotFamily, FamilyError> {
        let text = read(path)?;
        let file: RobotFamilyFile = parse(path, &text)?;
        Self::from_file(file, path)
    }

    /// Builds the family from a parsed file; `path` resolves relative paths and names errors.
    pub fn from_file(file: RobotFamilyFile, path: &Path) -> Result<RobotFamily, FamilyError> {
        let at = path.display().to_string();
        let invalid = |message: String| FamilyError::Invalid {
            file: at.clone(),
            message,
        };
        let base = match (&file.base.mjcf, &file.base.robot) {
            (Some(m), None) => {
                let p = path.parent().unwrap_or(Path::new(".")).join(m);
                let mut imported = crate::mjcf::import_file(&p)?;
                imported.robot.name = file.family.clone();
                imported.robot
            }
            (None, Some(r)) => r.to_desc(&file.family, "base.robot").map_err(invalid)?,
            _ => {
                return Err(invalid(
                    "[base] needs exactly one of `mjcf` or `robot`".into(),
                ))
            }
        };
        let mut seen_names = BTreeMap::new();
        let mut seen_ids = BTreeMap::new();
        let mut robots = Vec::new();
        for v in &file.robots {
            if seen_names.insert(v.name.clone(), ()).is_some() {
                return Err(invalid(format!("robot name `{}` is used twice", v.name)));
            }
            if seen_ids.insert(v.id, ()).is_some() {
                return Err(invalid(format!("robot id {} is used twice", v.id)));
            }
            let r = base.apply_variant(v).map_err(invalid)?;
            robots.push((v.id, r));
        }
        if robots.is_empty() {
            return Err(invalid("a family needs at least one [[robot]]".into()));
        }
        Ok(RobotFamily {
            name: file.family.clone(),
            base,
            robots,
            file,
        })
    }

    /// The robot with this name.
    pub fn by_name(&self, name: &str) -> Option<&(u32, RobotDesc)> {
        self.robots.iter().find(|(_, r)| r.name == name)
    }
}

/// A ground family file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundFamilyFile {
    /// The grounds.
    #[serde(rename = "ground")]
    pub grounds: Vec<GroundFile>,
}

/// Loads a ground family file; terrain segments are resolved against the family's grounds.
pub fn load_grounds(path: &Path) -> Result<Vec<GroundDesc>, FamilyError> {
    let text = read(path)?;
    let file: GroundFamilyFile = parse(path, &text)?;
    let at = path.display().to_string();
    let invalid = |message: String| FamilyError::Invalid {
        file: at.clone(),
        message,
    };
    let grounds: Vec<GroundDesc> = file.grounds.iter().map(GroundFile::to_desc).collect();
    let surfaces: BTreeMap<String, Surface> = grounds
        .iter()
        .map(|g| (g.name.clone(), g.surface))
        .collect();
    let mut ids = BTreeMap::new();
    let mut names = BTreeMap::new();
    let mut out = Vec::new();
    for mut g in grounds {
        if names.insert(g.name.clone(), ()).is_some() {
            return Err(invalid(format!("ground name `{}` is used twice", g.name)));
        }
        if ids.insert(g.id, ()).is_some() {
            return Err(invalid(format!("ground id {} is used twice", g.id)));
        }
        g.segment_surfaces = g
            .segments
            .iter()
            .map(|s| {
                surfaces.get(&s.ground).copied().ok_or_else(|| {
                    invalid(format!(
                        "ground `{}`: segment at x = {} names unknown ground `{}`",
                        g.name, s.x_start, s.ground
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        g.validate().map_err(invalid)?;
        out.push(g);
    }
    if out.is_empty() {
        return Err(invalid(
            "a ground family needs at least one [[ground]]".into(),
        ));
    }
    Ok(out)
}

/// The robot family file of a pool, or several (a pool of several skeletons).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum FamilyFiles {
    /// One family.
    One(PathBuf),
    /// Several, their robots in file order: family k's ids follow family k − 1's.
    Many(Vec<PathBuf>),
}

impl FamilyFiles {
    /// The files, in order.
    pub fn paths(&self) -> &[PathBuf] {
        match self {
            FamilyFiles::One(p) => std::slice::from_ref(p),
            FamilyFiles::Many(v) => v,
        }
    }
}

/// The pool file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoolFile {
    /// Robot family file (or files), relative to the pool file.
    pub robots: FamilyFiles,
    /// Ground family file, relative to the pool file.
    pub grounds: PathBuf,
    /// Names of the grounds that form the pool (others, e.g. terrain courses, stay usable
    /// by name).
    pub pool_grounds: Vec<String>,
    /// The training split, as `ROBOT:GROUND`.
    pub train: Vec<String>,
    /// The unseen split, as `ROBOT:GROUND`.
    pub unseen: Vec<String>,
}

/// Length of each ground of an `A-B-C` course named in a task (`ROBOT:A-B-C`), metres: the
/// spacing of the shipped `ice-grass-concrete` course.
pub const COURSE_SEGMENT_M: f64 = 2.0;

/// A stretch of a terrain course: where it starts along x and the pool ground whose
/// properties it has, hence whose embedding row a policy reads on it.
#[derive(Clone, Debug, PartialEq)]
pub struct Stretch {
    /// Start along x, metres (the first stretch starts at −∞).
    pub x_start: f64,
    /// The pool ground.
    pub ground: String,
    /// Its id (embedding row).
    pub ground_id: u32,
}

/// A task: one robot on one ground.
#[derive(Clone, Debug)]
pub struct Task {
    /// `ROBOT:GROUND`.
    pub name: String,
    /// Robot id (embedding index).
    pub robot_id: u32,
    /// Ground id (embedding index); on a course, its first stretch's.
    pub ground_id: u32,
    /// The robot.
    pub robot: RobotDesc,
    /// The ground.
    pub ground: GroundDesc,
    /// On a terrain course, its stretches in order ([`Pool::course_of`]); empty on a
    /// uniform ground.
    pub course: Vec<Stretch>,
}

/// The loaded task pool.
#[derive(Clone, Debug)]
pub struct Pool {
    /// The robot family.
    pub family: RobotFamily,
    /// All grounds of the ground file.
    pub grounds: Vec<GroundDesc>,
    /// The file as parsed.
    pub file: PoolFile,
}

/// The default pool shipped with strider (`sim/data/pool.toml`; built into the binary, see
/// [`crate::data`]).
pub fn default_pool_path() -> PathBuf {
    crate::data::data_dir().join("pool.toml")
}

/// The robot families of a pool as one: a single family as it is; several in order, each
/// one's ids shifted past the previous ones' (the embedding rows), names unique.
fn load_families(pool: &Path, dir: &Path, files: &FamilyFiles) -> Result<RobotFamily, FamilyError> {
    let invalid = |message: String| FamilyError::Invalid {
        file: pool.display().to_string(),
        message,
    };
    let mut families = files
        .paths()
        .iter()
        .map(|f| RobotFamily::load(&dir.join(f)));
    let mut merged = families
        .next()
        .ok_or_else(|| invalid("`robots` names no family file".into()))??;
    for family in families {
        let family = family?;
        let offset = merged
            .robots
            .iter()
            .map(|(id, _)| id + 1)
            .max()
            .unwrap_or(0);
        for (id, robot) in family.robots {
            if merged.robots.iter().any(|(_, r)| r.name == robot.name) {
                return Err(invalid(format!(
                    "robot `{}` is in two of its families",
                    robot.name
                )));
            }
            merged.robots.push((offset + id, robot));
        }
        merged.name = format!("{}+{}", merged.name, family.name);
    }
    Ok(merged)
}

impl Pool {
    /// Loads a pool file and the families it names, and checks the splits.
    pub fn load(path: &Path) -> Result<Pool, FamilyError> {
        let text = read(path)?;
        let file: PoolFile = parse(path, &text)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let family = load_families(path, dir, &file.robots)?;
        let grounds = load_grounds(&dir.join(&file.grounds))?;
        let pool = Pool {
            family,
            grounds,
            file,
        };
        let invalid = |message: String| FamilyError::Invalid {
            file: path.display().to_string(),
            message,
        };
        for g in &pool.file.pool_grounds {
            if !pool.grounds.iter().any(|x| &x.name == g) {
                return Err(invalid(format!("pool_grounds names unknown ground `{g}`")));
            }
        }
        for (split, list) in [("train", &pool.file.train), ("unseen", &pool.file.unseen)] {
            let mut seen = BTreeMap::new();
            for t in list {
                pool.task(t).map_err(|e| invalid(format!("{split}: {e}")))?;
                if seen.insert(t.clone(), ()).is_some() {
                    return Err(invalid(format!("{split}: task `{t}` is listed twice")));
                }
            }
        }
        if let Some(t) = pool
            .file
            .train
            .iter()
            .find(|t| pool.file.unseen.contains(t))
        {
            return Err(invalid(format!("task `{t}` is in both train and unseen")));
        }
        Ok(pool)
    }

    /// The default pool.
    pub fn load_default() -> Result<Pool, FamilyError> {
        Self::load(&default_pool_path())
    }

    /// Robot names by id (the embedding table's rows).
    pub fn robot_names(&self) -> Vec<String> {
        self.family
            .robots
            .iter()
            .map(|(_, r)| r.name.clone())
            .collect()
    }

    /// Ground names by id.
    pub fn ground_names(&self) -> Vec<String> {
        self.grounds.iter().map(|g| g.name.clone()).collect()
    }

    /// Resolves `ROBOT:GROUND`.
    pub fn task(&self, name: &str) -> Result<Task, String> {
        let (r, g) = name
            .split_once(':')
            .ok_or_else(|| format!("task `{name}` is not of the form ROBOT:GROUND"))?;
        let (robot_id, robot) = self.family.by_name(r).cloned().ok_or_else(|| {
            format!(
                "unknown robot `{r}` (robots: {})",
                self.family
                    .robots
                    .iter()
                    .map(|(_, r)| r.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })?;
        let ground = match self.grounds.iter().find(|x| x.name == g) {
            Some(ground) => ground.clone(),
            None if g.contains('-') => self.course(g, COURSE_SEGMENT_M)?,
            None => {
                return Err(format!(
                    "unknown ground `{g}` (grounds: {}; or a course of them, `A-B-C`)",
                    self.grounds
                        .iter()
                        .map(|g| g.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            }
        };
        let course = self.course_of(&ground);
        Ok(Task {
            name: name.to_owned(),
            robot_id,
            ground_id: course.first().map_or(ground.id, |s| s.ground_id),
            robot,
            ground,
            course,
        })
    }

    /// The course `name`: pool grounds joined by `-` (`concrete-grass-ice`: concrete, grass
    /// from `segment_m` on, ice from twice that), as one ground with segments, named `name`.
    pub fn course(&self, name: &str, segment_m: f64) -> Result<GroundDesc, String> {
        let parts: Vec<&GroundDesc> = name
            .split('-')
            .map(|p| {
                self.grounds
                    .iter()
                    .find(|g| g.name == p && g.segments.is_empty())
                    .ok_or_else(|| {
                        format!("course `{name}`: `{p}` is not a ground without segments")
                    })
            })
            .collect::<Result<_, _>>()?;
        if parts.len() < 2 {
            return Err(format!("course `{name}` needs two grounds or more (`A-B`)"));
        }
        if !(segment_m.is_finite() && segment_m > 0.0) {
            return Err(format!(
                "course `{name}`: segment length {segment_m} is not a positive number of metres"
            ));
        }
        let mut g = parts[0].clone();
        g.name = name.to_owned();
        g.description = format!("terrain course: {}", name.replace('-', ", then "));
        for (k, p) in parts.iter().enumerate().skip(1) {
            g.segments.push(TerrainSegment {
                x_start: k as f64 * segment_m,
                ground: p.name.clone(),
            });
            g.segment_surfaces.push(p.surface);
        }
        Ok(g)
    }

    /// The stretches of `ground` (empty if it has no segments): before its first segment
    /// the ground without segments whose surface it has (else its own row), then each
    /// segment's ground.
    pub fn course_of(&self, ground: &GroundDesc) -> Vec<Stretch> {
        if ground.segments.is_empty() {
            return Vec::new();
        }
        let base = self
            .grounds
            .iter()
            .find(|g| g.segments.is_empty() && g.surface == ground.surface)
            .unwrap_or(ground);
        let mut v = vec![Stretch {
            x_start: f64::NEG_INFINITY,
            ground: base.name.clone(),
            ground_id: base.id,
        }];
        for s in &ground.segments {
            let id = self
                .grounds
                .iter()
                .find(|g| g.name == s.ground)
                .map(|g| g.id);
            v.push(Stretch {
                x_start: s.x_start,
                ground: s.ground.clone(),
                // The loader has checked that every segment names a ground.
                ground_id: id.unwrap_or(ground.id),
            });
        }
        v
    }

    /// The tasks of a split (`train` or `unseen`).
    pub fn split(&self, which: &str) -> Result<Vec<Task>, String> {
        let list = match which {
            "train" => &self.file.train,
            "unseen" => &self.file.unseen,
            other => return Err(format!("unknown split `{other}` (train, unseen)")),
        };
        list.iter().map(|t| self.task(t)).collect()
    }

    /// Splits as the paper sets them up: robot `i` trains on pool ground `i mod G` and is
    /// unseen on ground `(i + 2) mod G` (G = number of pool grounds, ≥ 3).
    pub fn default_splits(robots: &[String], grounds: &[String]) -> (Vec<String>, Vec<String>) {
        let g = grounds.len().max(1);
        let train = robots
            .iter()
            .enumerate()
            .map(|(i, r)| format!("{r}:{}", grounds[i % g]))
            .collect();
        let unseen = robots
            .iter()
            .enumerate()
            .map(|(i, r)| format!("{r}:{}", grounds[(i + 2) % g]))
            .collect();
        (train, unseen)
    }
}
