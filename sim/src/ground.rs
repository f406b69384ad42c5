//! Ground descriptions: plain data for the surface a robot walks on.
//!
//! A ground has contact properties (friction with an explicit combine rule, restitution,
//! softness) and a slope, and may be split along x into terrain segments with their own
//! properties, so one episode can cross from "snow" to "grass". `world` turns it into physics.
//!
//! Ground contacts are MuJoCo-style soft constraints (see `soft` and `world`), evaluated per
//! contact point with the properties of the segment under that point:
//! - friction: `combine(geom friction, ground friction)` with the ground's
//!   [`FrictionCombine`] rule;
//! - softness: MuJoCo's `solref` time constant and `solimp` impedance of the contact (a
//!   longer time constant and a lower impedance make a softer ground that the foot sinks into);
//! - restitution: sets the damping ratio of the contact spring, `ζ = −ln e / √(π² + ln² e)`
//!   (the bounce of a damped spring), `e = 0` meaning critical damping (MuJoCo's default);
//! - slope: the world is rotated, not the ground: gravity is tilted by the slope angle, so
//!   heights and pitch stay measured from the surface and Hopper's health rules keep meaning.

use crate::soft::SoftConstraint;
use serde::{Deserialize, Serialize};

/// How a geom's friction coefficient and the ground's are combined into the contact's.
///
/// MuJoCo takes the maximum; with the Hopper's foot at 2.0 that hides any ground below 2.0,
/// so strider's ground variants default to `min`: the slipperier surface wins.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrictionCombine {
    /// `max(geom, ground)` — MuJoCo's rule.
    Max,
    /// `min(geom, ground)` — the slipperier surface wins.
    Min,
    /// `(geom + ground) / 2`.
    Average,
    /// `geom × ground`.
    Multiply,
}

impl FrictionCombine {
    /// The combined coefficient.
    pub fn combine(self, geom: f64, ground: f64) -> f64 {
        match self {
            FrictionCombine::Max => geom.max(ground),
            FrictionCombine::Min => geom.min(ground),
            FrictionCombine::Average => 0.5 * (geom + ground),
            FrictionCombine::Multiply => geom * ground,
        }
    }
}

/// Contact softness in MuJoCo's terms: the contact's `solref` time constant and its
/// `solimp` impedance `[d0, dwidth, width]` (midpoint 0.5, power 2).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Softness {
    /// Time constant of the contact spring, seconds (MuJoCo default 0.02).
    pub timeconst: f64,
    /// Impedance `[d0, dwidth, width]` (MuJoCo default `[0.9, 0.95, 0.001]`; the Hopper's
    /// geoms use `[0.8, 0.8, 0.01]`).
    pub impedance: [f64; 3],
}

/// The row of a schedule along x (`(x_start, row)` in increasing `x_start`) at `x`: the last
/// entry's with `x_start ≤ x`, the first entry's below every start, `default` if empty.
pub fn row_at<T: Copy>(schedule: &[(f64, T)], x: f64, default: T) -> T {
    let first = schedule.first().map_or(default, |s| s.1);
    schedule
        .iter()
        .take_while(|(start, _)| x >= *start)
        .last()
        .map_or(first, |s| s.1)
}

/// A stretch of terrain starting at `x_start` (metres) and running to the next segment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerrainSegment {
    /// Where the segment starts along x, in metres.
    pub x_start: f64,
    /// Name of the ground whose properties this segment has (e.g. "snow").
    pub ground: String,
}

/// Contact properties of one surface.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Surface {
    /// How geom and ground frictions combine.
    pub friction_combine: FrictionCombine,
    /// Friction coefficient of the ground.
    pub friction: f64,
    /// Coefficient of restitution in [0, 1].
    #[serde(default)]
    pub restitution: f64,
    /// Contact softness.
    pub softness: Softness,
}

/// A ground as written in a ground family file (`[[ground]]`): the surface fields sit at
/// the top level of the entry. (Kept separate from [`GroundDesc`] because serde's `flatten`
/// would lose the line numbers of errors.)
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundFile {
    /// Stable name.
    pub name: String,
    /// Stable id.
    pub id: u32,
    /// Free-text description.
    #[serde(default)]
    pub description: String,
    /// How geom and ground frictions combine.
    pub friction_combine: FrictionCombine,
    /// Friction coefficient.
    pub friction: f64,
    /// Coefficient of restitution in [0, 1].
    #[serde(default)]
    pub restitution: f64,
    /// Contact softness.
    pub softness: Softness,
    /// Slope in degrees.
    #[serde(default)]
    pub slope_deg: f64,
    /// Terrain segments.
    #[serde(default)]
    pub segments: Vec<TerrainSegment>,
}

impl GroundFile {
    /// The description (segments still to be resolved by the loader).
    pub fn to_desc(&self) -> GroundDesc {
        GroundDesc {
            name: self.name.clone(),
            id: self.id,
            description: self.description.clone(),
            surface: Surface {
                friction_combine: self.friction_combine,
                friction: self.friction,
                restitution: self.restitution,
                softness: self.softness,
            },
            slope_deg: self.slope_deg,
            segments: self.segments.clone(),
            segment_surfaces: Vec::new(),
        }
    }
}

/// A ground: surface properties, combine rule, slope and optional terrain segments.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundDesc {
    /// Stable name (tasks and embeddings refer to it).
    pub name: String,
    /// Stable id (the index of its embedding vector).
    pub id: u32,
    /// Free-text description.
    pub description: String,
    /// The surface properties (of the whole ground, or before the first segment).
    pub surface: Surface,
    /// Slope in degrees; positive means uphill when walking towards +x.
    pub slope_deg: f64,
    /// Terrain segments along x, in increasing `x_start`.
    pub segments: Vec<TerrainSegment>,
    /// The resolved surfaces of `segments` (same order); filled by the loader.
    pub segment_surfaces: Vec<Surface>,
}

impl Surface {
    /// The damping ratio that gives this surface's restitution.
    pub fn dampratio(&self) -> f64 {
        let e = self.restitution;
        if e <= 0.0 {
            1.0
        } else {
            let l = e.min(0.999).ln();
            -l / (std::f64::consts::PI.powi(2) + l * l).sqrt()
        }
    }

    /// The contact's soft-constraint parameters.
    pub fn soft_constraint(&self) -> SoftConstraint {
        let [d0, dwidth, width] = self.softness.impedance;
        SoftConstraint {
            solref: [self.softness.timeconst, self.dampratio()],
            solimp: [d0, dwidth, width, 0.5, 2.0],
        }
    }
}

impl GroundDesc {
    /// The surface under position `x`.
    pub fn surface_at(&self, x: f64) -> &Surface {
        let mut s = &self.surface;
        for (seg, surf) in self.segments.iter().zip(&self.segment_surfaces) {
            if x >= seg.x_start {
                s = surf;
            }
        }
        s
    }

    /// The index of the segment under `x` (0 = the ground's own surface, `k + 1` = segment `k`).
    pub fn segment_index_at(&self, x: f64) -> usize {
        self.segments.iter().take_while(|s| x >= s.x_start).count()
    }

    /// MuJoCo's Hopper-v5 floor: friction 1.0 combined by `max`, no restitution, the
    /// Hopper's contact softness (`solref = [0.02, 1]`, `solimp = [0.8, 0.8, 0.01]`).
    pub fn mujoco_default() -> Self {
        GroundDesc {
            name: "mujoco".into(),
            id: 0,
            description: "MuJoCo's default floor: friction 1.0, combined by max".into(),
            surface: Surface {
                friction_combine: FrictionCombine::Max,
                friction: 1.0,
                restitution: 0.0,
                softness: Softness {
                    timeconst: 0.02,
                    impedance: [0.8, 0.8, 0.01],
                },
            },
            slope_deg: 0.0,
            segments: Vec::new(),
            segment_surfaces: Vec::new(),
        }
    }

    /// Checks value ranges; `what` names the source in error messages.
    pub fn validate(&self) -> Result<(), String> {
        let check = |s: &Surface, at: &str| -> Result<(), String> {
            if !(s.friction.is_finite() && s.friction >= 0.0) {
                return Err(format!("{at}: friction {} must be ≥ 0", s.friction));
            }
            if !(0.0..=1.0).contains(&s.restitution) {
                return Err(format!(
                    "{at}: restitution {} must be in [0, 1]",
                    s.restitution
                ));
            }
            if !(s.softness.timeconst.is_finite() && s.softness.timeconst > 0.0) {
                return Err(format!("{at}: softness.timeconst must be > 0"));
            }
            let [d0, dw, w] = s.softness.impedance;
            if !(0.0 < d0 && d0 < 1.0 && 0.0 < dw && dw < 1.0 && w >= 0.0) {
                return Err(format!(
                    "{at}: softness.impedance [d0, dwidth, width] needs 0 < d0, dwidth < 1 and width ≥ 0"
                ));
            }
            Ok(())
        };
        check(&self.surface, &format!("ground `{}`", self.name))?;
        if !(self.slope_deg.is_finite() && self.slope_deg.abs() < 45.0) {
            return Err(format!(
                "ground `{}`: slope_deg {} must be within ±45",
                self.name, self.slope_deg
            ));
        }
        for w in self.segments.windows(2) {
            if w[1].x_start <= w[0].x_start {
                return Err(format!(
                    "ground `{}`: segments must have increasing x_start",
                    self.name
                ));
            }
        }
        for (seg, s) in self.segments.iter().zip(&self.segment_surfaces) {
            check(
                s,
                &format!("ground `{}`, segment at x = {}", self.name, seg.x_start),
            )?;
        }
        Ok(())
    }
}
