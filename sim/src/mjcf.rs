//! Import of planar MuJoCo (MJCF) models into a [`RobotDesc`].
//!
//! Owns the translation from MJCF's tree of bodies, joints, geoms and motors to strider's
//! plain description. It accepts the subset that planar locomotion models use (Gymnasium's
//! Hopper, Walker2d, HalfCheetah) and refuses everything else with an error that lists the
//! unsupported features and where they are: nothing that changes the physics is skipped
//! silently. Settings it reads but models only approximately (solver parameters, contact
//! softness, the time step) are returned as notes.
//!
//! Rules: the root body carries the planar root (slide x, slide z, hinge y, any order); every
//! other body carries exactly one hinge about ±y; all geoms are capsules; rotations are about y.

use crate::robot::{BodyDesc, CapsuleDesc, JointDesc, RobotDesc, Skeleton};
use crate::soft::SoftConstraint;
use roxmltree::{Document, Node};
use std::collections::BTreeMap;
use std::path::Path;

/// An MJCF import failure, with the file and line where it applies.
#[derive(Debug, thiserror::Error)]
pub enum MjcfError {
    /// The file could not be read.
    #[error("{file}: cannot read: {error}")]
    Io {
        /// File path.
        file: String,
        /// Why (in the message, so not also the error's source: printed once).
        error: std::io::Error,
    },
    /// The XML is malformed.
    #[error("{file}: malformed XML: {message}")]
    Xml {
        /// File path.
        file: String,
        /// Parser message (includes line and column).
        message: String,
    },
    /// A value is missing or wrong.
    #[error("{file}:{line}: <{element}> {field}: {message}")]
    Field {
        /// File path.
        file: String,
        /// 1-based line.
        line: u32,
        /// Element name.
        element: String,
        /// Attribute or child.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The model uses features strider does not simulate.
    #[error("{file}: unsupported MJCF features (strider will not skip them silently):\n{}", list.join("\n"))]
    Unsupported {
        /// File path.
        file: String,
        /// One line per feature: `line N: what`.
        list: Vec<String>,
    },
}

/// A successful import: the robot plus what was approximated.
#[derive(Debug, Clone)]
pub struct Imported {
    /// The robot.
    pub robot: RobotDesc,
    /// Settings read but modelled approximately (one sentence each).
    pub notes: Vec<String>,
    /// MuJoCo's `opt.timestep` in the file (strider steps at its skeleton's,
    /// [`crate::robot::Skeleton::physics`]).
    pub timestep: f64,
}

/// Imports an MJCF file (a shipped model is found even without the source tree, see
/// [`crate::data`]).
pub fn import_file(path: &Path) -> Result<Imported, MjcfError> {
    let file = path.display().to_string();
    let text = crate::data::read_to_string(path).map_err(|error| MjcfError::Io {
        file: file.clone(),
        error,
    })?;
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "robot".into());
    import_str(&text, &file, &name)
}

/// Planar rigid transform: rotation about y (MuJoCo sense) then translation.
#[derive(Clone, Copy, Debug)]
struct Frame {
    pos: [f64; 2],
    angle: f64,
}

impl Frame {
    fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle.sin_cos();
        // Rotation about +y by θ: x' = c·x + s·z, z' = −s·x + c·z.
        [
            self.pos[0] + c * p[0] + s * p[1],
            self.pos[1] - s * p[0] + c * p[1],
        ]
    }
    fn compose(&self, child: Frame) -> Frame {
        Frame {
            pos: self.apply(child.pos),
            angle: self.angle + child.angle,
        }
    }
}

struct Ctx<'a> {
    file: &'a str,
    text: &'a str,
    degrees: bool,
    defaults: BTreeMap<&'static str, BTreeMap<String, String>>,
    unsupported: Vec<String>,
    notes: Vec<String>,
}

const GEOM_ATTRS: &[&str] = &[
    "name",
    "type",
    "size",
    "fromto",
    "pos",
    "quat",
    "axisangle",
    "euler",
    "friction",
    "density",
    "mass",
    "contype",
    "conaffinity",
    "condim",
    "margin",
    "solimp",
    "solref",
    "rgba",
    "material",
    "group",
];
const JOINT_ATTRS: &[&str] = &[
    "name",
    "type",
    "axis",
    "pos",
    "range",
    "limited",
    "damping",
    "armature",
    "stiffness",
    "ref",
    "solimplimit",
    "solreflimit",
    "group",
];
const BODY_ATTRS: &[&str] = &["name", "pos", "quat", "axisangle", "euler"];
const MOTOR_ATTRS: &[&str] = &["name", "joint", "gear", "ctrlrange", "ctrllimited"];
/// Elements that only affect visuals, sizes of buffers or the viewer.
const IGNORED: &[&str] = &[
    "asset",
    "visual",
    "size",
    "statistic",
    "camera",
    "light",
    "site",
    "sensor",
    "extension",
];

impl<'a> Ctx<'a> {
    fn line(&self, n: Node) -> u32 {
        let pos = self.text[..n.range().start].matches('\n').count();
        pos as u32 + 1
    }

    fn field_err(&self, n: Node, field: &str, message: impl Into<String>) -> MjcfError {
        MjcfError::Field {
            file: self.file.into(),
            line: self.line(n),
            element: n.tag_name().name().into(),
            field: field.into(),
            message: message.into(),
        }
    }

    fn unsupported(&mut self, n: Node, what: impl Into<String>) {
        let line = self.line(n);
        self.unsupported
            .push(format!("  line {line}: {}", what.into()));
    }

    /// Attribute with the top-level `<default>` as fallback.
    fn attr(&self, n: Node<'a, 'a>, kind: &'static str, name: &str) -> Option<String> {
        n.attribute(name)
            .map(str::to_owned)
            .or_else(|| self.defaults.get(kind).and_then(|d| d.get(name)).cloned())
    }

    fn nums(
        &self,
        n: Node<'a, 'a>,
        kind: &'static str,
        name: &str,
    ) -> Result<Option<Vec<f64>>, MjcfError> {
        let Some(v) = self.attr(n, kind, name) else {
            return Ok(None);
        };
        v.split_whitespace()
            .map(|t| {
                t.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| self.field_err(n, name, format!("`{t}` is not a finite number")))
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Some)
    }

    fn num(
        &self,
        n: Node<'a, 'a>,
        kind: &'static str,
        name: &str,
        default: f64,
    ) -> Result<f64, MjcfError> {
        Ok(match self.nums(n, kind, name)? {
            Some(v) if v.len() == 1 => v[0],
            Some(v) if !v.is_empty() && name == "friction" => v[0],
            Some(v) => {
                return Err(self.field_err(
                    n,
                    name,
                    format!("expected 1 number, found {}", v.len()),
                ))
            }
            None => default,
        })
    }

    fn vec_n(
        &self,
        n: Node<'a, 'a>,
        kind: &'static str,
        name: &str,
        len: usize,
    ) -> Result<Option<Vec<f64>>, MjcfError> {
        match self.nums(n, kind, name)? {
            Some(v) if v.len() >= len => Ok(Some(v)),
            Some(v) => Err(self.field_err(
                n,
                name,
                format!("expected {len} numbers, found {}", v.len()),
            )),
            None => Ok(None),
        }
    }

    fn angle(&self, a: f64) -> f64 {
        if self.degrees {
            a.to_radians()
        } else {
            a
        }
    }

    fn check_attrs(&mut self, n: Node, allowed: &[&str]) {
        for a in n.attributes() {
            if !allowed.contains(&a.name()) {
                let msg = format!("<{}> attribute `{}`", n.tag_name().name(), a.name());
                self.unsupported(n, msg);
            }
        }
    }

    /// Planar orientation of a body or geom: the rotation about y, from quat/axisangle/euler.
    fn orientation(&mut self, n: Node<'a, 'a>, kind: &'static str) -> Result<f64, MjcfError> {
        if let Some(q) = self.vec_n(n, kind, "quat", 4)? {
            let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
            if x.abs() > 1e-9 || z.abs() > 1e-9 {
                self.unsupported(n, "rotation not about the y axis (quat)");
            }
            return Ok(2.0 * y.atan2(w));
        }
        if let Some(a) = self.vec_n(n, kind, "axisangle", 4)? {
            if a[0].abs() > 1e-9 || a[2].abs() > 1e-9 {
                self.unsupported(n, "rotation not about the y axis (axisangle)");
            }
            return Ok(self.angle(a[3]) * a[1].signum());
        }
        if let Some(e) = self.vec_n(n, kind, "euler", 3)? {
            if e[0].abs() > 1e-9 || e[2].abs() > 1e-9 {
                self.unsupported(n, "rotation not about the y axis (euler)");
            }
            return Ok(self.angle(e[1]));
        }
        Ok(0.0)
    }

    fn pos(&self, n: Node<'a, 'a>, kind: &'static str) -> Result<[f64; 2], MjcfError> {
        Ok(match self.vec_n(n, kind, "pos", 3)? {
            Some(p) => {
                if p[1].abs() > 1e-9 {
                    return Err(self.field_err(n, "pos", "y must be 0 in a planar model"));
                }
                [p[0], p[2]]
            }
            None => [0.0, 0.0],
        })
    }
}

/// Imports MJCF text; `file` names it in errors, `name` becomes the robot's name.
pub fn import_str(text: &str, file: &str, name: &str) -> Result<Imported, MjcfError> {
    let doc = Document::parse(text).map_err(|e| MjcfError::Xml {
        file: file.into(),
        message: e.to_string(),
    })?;
    let root = doc.root_element();
    let mut ctx = Ctx {
        file,
        text,
        degrees: true,
        defaults: BTreeMap::new(),
        unsupported: Vec::new(),
        notes: Vec::new(),
    };
    if root.tag_name().name() != "mujoco" {
        return Err(ctx.field_err(root, "root", "the root element must be <mujoco>"));
    }
    let top = ctx.top_level(root)?;
    let skeleton = Skeleton::of_model(root.attribute("model").unwrap_or(""));
    let (dt, integrator) = skeleton.physics();
    if (top.timestep - dt).abs() > 1e-12 {
        ctx.notes.push(format!(
            "timestep {} s in the file; strider steps a {} every {dt} s",
            top.timestep,
            skeleton.as_str()
        ));
    }
    let file_integrator = top.integrator.as_deref().unwrap_or("Euler");
    let ours = match integrator {
        crate::world::Integrator::Rk4 => "RK4",
        crate::world::Integrator::Euler => "Euler",
    };
    if !file_integrator.eq_ignore_ascii_case(ours) {
        ctx.notes.push(format!(
            "integrator {file_integrator} in the file; strider integrates a {} with {ours}",
            skeleton.as_str()
        ));
    }
    let worldbody = top
        .worldbody
        .ok_or_else(|| ctx.field_err(root, "worldbody", "missing"))?;
    let robot_root = ctx.robot_root(worldbody)?;
    let (mut bodies, origin, root_ref) = ctx.body_tree(robot_root)?;
    ctx.motors(top.actuator, &mut bodies, worldbody)?;
    if !ctx.unsupported.is_empty() {
        return Err(MjcfError::Unsupported {
            file: file.into(),
            list: ctx.unsupported,
        });
    }
    let mut robot = RobotDesc {
        name: name.into(),
        bodies,
        origin,
        root_ref,
        skeleton,
    };
    if let Some(total) = top.total_mass {
        let scale = total / robot.total_mass();
        for b in &mut robot.bodies {
            b.mass_scale *= scale;
        }
    }
    robot.validate().map_err(|e| MjcfError::Field {
        file: file.into(),
        line: 1,
        element: "mujoco".into(),
        field: "model".into(),
        message: e.to_string(),
    })?;
    Ok(Imported {
        robot,
        notes: ctx.notes,
        timestep: top.timestep,
    })
}

/// What the top level of an MJCF file gives beyond the defaults and notes it records.
struct TopLevel<'a> {
    total_mass: Option<f64>,
    timestep: f64,
    /// `<option integrator>` (MuJoCo's default: Euler).
    integrator: Option<String>,
    worldbody: Option<Node<'a, 'a>>,
    actuator: Option<Node<'a, 'a>>,
}

/// The MJCF importer's parsers, one per element: each reads its element's attributes and
/// children, records what it does not support, and returns what it describes.
impl<'a> Ctx<'a> {
    /// `<mujoco>`'s children: `<compiler>`, `<default>`, `<option>` read here; the
    /// world body and the actuators returned.
    fn top_level(&mut self, root: Node<'a, 'a>) -> Result<TopLevel<'a>, MjcfError> {
        let mut top = TopLevel {
            total_mass: None,
            timestep: 0.002,
            integrator: None,
            worldbody: None,
            actuator: None,
        };
        for child in root.children().filter(Node::is_element) {
            match child.tag_name().name() {
                "compiler" => self.compiler(child, &mut top.total_mass)?,
                "default" => self.default(child),
                "option" => self.option(child, &mut top.timestep, &mut top.integrator)?,
                "worldbody" => top.worldbody = Some(child),
                "actuator" => top.actuator = Some(child),
                t if IGNORED.contains(&t) => {}
                t => {
                    let m = format!("<{t}>");
                    self.unsupported(child, m)
                }
            }
        }
        Ok(top)
    }

    /// `<compiler>`: the angle unit and `settotalmass`.
    fn compiler(
        &mut self,
        child: Node<'a, 'a>,
        total_mass: &mut Option<f64>,
    ) -> Result<(), MjcfError> {
        for a in child.attributes() {
            match (a.name(), a.value()) {
                ("angle", "degree") => self.degrees = true,
                ("angle", "radian") => self.degrees = false,
                ("inertiafromgeom", "true") | ("coordinate", "local") => {}
                ("settotalmass", v) => {
                    *total_mass = Some(
                        v.parse::<f64>()
                            .map_err(|_| self.field_err(child, "settotalmass", "not a number"))?,
                    )
                }
                (k, v) => {
                    let m = format!("<compiler {k}=\"{v}\">");
                    self.unsupported(child, m)
                }
            }
        }
        Ok(())
    }

    /// `<default>`: one class of joint, geom and motor defaults.
    fn default(&mut self, child: Node<'a, 'a>) {
        for d in child.children().filter(Node::is_element) {
            let kind: &'static str = match d.tag_name().name() {
                "joint" => "joint",
                "geom" => "geom",
                "motor" => "motor",
                other => {
                    let m = format!("<default> child <{other}> (nested classes)");
                    self.unsupported(d, m);
                    continue;
                }
            };
            let map = self.defaults.entry(kind).or_default();
            for a in d.attributes() {
                map.insert(a.name().to_owned(), a.value().to_owned());
            }
        }
        if child.attribute("class").is_some() {
            self.unsupported(child, "<default class=…>");
        }
    }

    /// `<option>`: the time step and the integrator (noted where they are not the
    /// skeleton's), gravity.
    fn option(
        &mut self,
        child: Node<'a, 'a>,
        timestep: &mut f64,
        integrator: &mut Option<String>,
    ) -> Result<(), MjcfError> {
        for a in child.attributes() {
            match a.name() {
                "timestep" => {
                    *timestep = a
                        .value()
                        .parse::<f64>()
                        .map_err(|_| self.field_err(child, "timestep", "not a number"))?
                }
                "gravity"
                    if a.value().split_whitespace().collect::<Vec<_>>() == ["0", "0", "-9.81"] => {}
                "integrator" => *integrator = Some(a.value().to_string()),
                k => {
                    let m = format!("<option {k}=…>");
                    self.unsupported(child, m)
                }
            }
        }
        Ok(())
    }

    /// The world body's one robot body (beside an optional floor plane).
    fn robot_root(&mut self, worldbody: Node<'a, 'a>) -> Result<Node<'a, 'a>, MjcfError> {
        // The world body may hold the floor (a plane) and exactly one robot body.
        let mut robot_roots = Vec::new();
        for c in worldbody.children().filter(Node::is_element) {
            match c.tag_name().name() {
                "geom" if self.attr(c, "geom", "type").as_deref() == Some("plane") => {}
                "body" => robot_roots.push(c),
                t if IGNORED.contains(&t) => {}
                t => {
                    let m = format!("<worldbody> child <{t}> (only a floor plane and one body)");
                    self.unsupported(c, m)
                }
            }
        }
        if robot_roots.len() != 1 {
            return Err(self.field_err(
                worldbody,
                "body",
                format!(
                    "expected exactly one robot body, found {}",
                    robot_roots.len()
                ),
            ));
        }
        Ok(robot_roots[0])
    }

    /// The robot's bodies depth-first from `root`, with the planar root's origin and
    /// reference positions.
    #[allow(clippy::type_complexity)]
    fn body_tree(
        &mut self,
        root: Node<'a, 'a>,
    ) -> Result<(Vec<BodyDesc>, [f64; 2], [f64; 2]), MjcfError> {
        let mut bodies: Vec<BodyDesc> = Vec::new();
        let mut origin = [0.0; 2];
        let mut root_ref = [0.0; 2];
        let mut stack = vec![(
            root,
            None::<usize>,
            Frame {
                pos: [0.0, 0.0],
                angle: 0.0,
            },
        )];
        let mut notes_solver = false;
        while let Some((bnode, parent, parent_frame)) = stack.pop() {
            self.check_attrs(bnode, BODY_ATTRS);
            let local = Frame {
                pos: self.pos(bnode, "body")?,
                angle: self.orientation(bnode, "body")?,
            };
            let frame = parent_frame.compose(local);
            let bname = bnode.attribute("name").unwrap_or("body").to_owned();
            let mut geoms = Vec::new();
            let mut hinges = Vec::new();
            let mut root_dofs = Vec::new();
            let mut children = Vec::new();
            for c in bnode.children().filter(Node::is_element) {
                match c.tag_name().name() {
                    "geom" => {
                        if let Some(g) = self.capsule(c, frame, &mut notes_solver)? {
                            geoms.push(g);
                        }
                    }
                    "joint" => self.joint(c, &mut hinges, &mut root_dofs)?,
                    "body" => children.push(c),
                    "inertial" => self.unsupported(c, "<inertial> (masses come from geoms)"),
                    "freejoint" => self.unsupported(c, "<freejoint> (planar models only)"),
                    t if IGNORED.contains(&t) => {}
                    t => {
                        let m = format!("<body> child <{t}>");
                        self.unsupported(c, m)
                    }
                }
            }
            self.stand_in_geom(bnode, &bname, frame, &mut geoms)?;
            let mut joint = None;
            if parent.is_none() {
                // The root: slide x, slide z and a hinge about y.
                let dirs: Vec<usize> = root_dofs.iter().map(|d| d.1).collect();
                if hinges.len() != 1
                    || !(dirs.contains(&0) && dirs.contains(&1))
                    || root_dofs.len() != 2
                {
                    if !self.unsupported.is_empty() {
                        break;
                    }
                    return Err(self.field_err(
                        bnode,
                        "joint",
                        "the root body needs slide x, slide z and one hinge about y (planar root)",
                    ));
                }
                origin = frame.pos;
                for (_, dir, r) in &root_dofs {
                    root_ref[*dir] = *r;
                }
            } else {
                if !root_dofs.is_empty() {
                    self.unsupported(bnode, format!("slide joint on non-root body `{bname}`"));
                }
                if hinges.len() != 1 {
                    if !self.unsupported.is_empty() {
                        break;
                    }
                    return Err(self.field_err(
                        bnode,
                        "joint",
                        format!(
                            "body `{bname}` needs exactly one hinge, found {}",
                            hinges.len()
                        ),
                    ));
                }
                joint = Some(self.hinge(hinges[0], frame)?);
            }
            let idx = bodies.len();
            bodies.push(BodyDesc {
                name: bname,
                parent,
                joint,
                geoms,
                mass_scale: 1.0,
            });
            // Depth-first, children in document order.
            for c in children.into_iter().rev() {
                stack.push((c, Some(idx), frame));
            }
        }
        if notes_solver {
            self.notes
                .push("geom solref/solimp: the ground's softness sets the contacts instead".into());
        }
        Ok((bodies, origin, root_ref))
    }

    /// A body without a capsule is an error — unless its geoms were unsupported (already
    /// listed): then a stand-in keeps the tree walk going, so that every unsupported
    /// feature is reported at once.
    fn stand_in_geom(
        &self,
        bnode: Node<'a, 'a>,
        bname: &str,
        frame: Frame,
        geoms: &mut Vec<CapsuleDesc>,
    ) -> Result<(), MjcfError> {
        if geoms.is_empty() {
            if self.unsupported.is_empty() {
                return Err(self.field_err(
                    bnode,
                    "geom",
                    format!("body `{bname}` has no capsule geom"),
                ));
            }
            // Its geoms are unsupported (already listed): a stand-in keeps the tree walk
            // going so that every unsupported feature gets reported at once.
            geoms.push(CapsuleDesc {
                from: frame.pos,
                to: frame.pos,
                radius: 0.01,
                friction: 1.0,
                density: 1000.0,
                contype: 0,
                conaffinity: 0,
            });
        }
        Ok(())
    }

    /// A `<geom>` in body frame `frame`: a capsule, or `None` when unsupported (listed).
    /// Sets `notes_solver` when it carries solver parameters.
    fn capsule(
        &mut self,
        c: Node<'a, 'a>,
        frame: Frame,
        notes_solver: &mut bool,
    ) -> Result<Option<CapsuleDesc>, MjcfError> {
        self.check_attrs(c, GEOM_ATTRS);
        let ty = self
            .attr(c, "geom", "type")
            .unwrap_or_else(|| "sphere".into());
        if ty != "capsule" {
            let m = format!("geom type `{ty}` (only capsules)");
            self.unsupported(c, m);
            return Ok(None);
        }
        let size = self
            .vec_n(c, "geom", "size", 1)?
            .ok_or_else(|| self.field_err(c, "size", "missing"))?;
        let radius = size[0];
        let (from, to) = if let Some(ft) = self.vec_n(c, "geom", "fromto", 6)? {
            if ft[1].abs() > 1e-9 || ft[4].abs() > 1e-9 {
                return Err(self.field_err(c, "fromto", "y must be 0 in a planar model"));
            }
            (frame.apply([ft[0], ft[2]]), frame.apply([ft[3], ft[5]]))
        } else {
            let half = *size.get(1).ok_or_else(|| {
                self.field_err(
                    c,
                    "size",
                    "a capsule without fromto needs `radius half-length`",
                )
            })?;
            let g = frame.compose(Frame {
                pos: self.pos(c, "geom")?,
                angle: self.orientation(c, "geom")?,
            });
            (g.apply([0.0, -half]), g.apply([0.0, half]))
        };
        let friction = self.num(c, "geom", "friction", 1.0)?;
        let mut density = self.num(c, "geom", "density", 1000.0)?;
        let capsule = CapsuleDesc {
            from,
            to,
            radius,
            friction,
            density,
            contype: self.num(c, "geom", "contype", 1.0)? as u32,
            conaffinity: self.num(c, "geom", "conaffinity", 1.0)? as u32,
        };
        if let Some(m) = c.attribute("mass") {
            let m: f64 = m
                .parse()
                .map_err(|_| self.field_err(c, "mass", "not a number"))?;
            let (m1, _) = capsule.mass_inertia(1.0);
            density = m / m1;
        }
        if c.attribute("solref").is_some()
            || c.attribute("solimp").is_some()
            || self
                .defaults
                .get("geom")
                .is_some_and(|d| d.contains_key("solref"))
        {
            *notes_solver = true;
        }
        Ok(Some(CapsuleDesc { density, ..capsule }))
    }

    /// A `<joint>`: a hinge into `hinges`, a slide of the planar root into `root_dofs`
    /// (its direction and reference), anything else listed as unsupported.
    #[allow(clippy::type_complexity)]
    fn joint(
        &mut self,
        c: Node<'a, 'a>,
        hinges: &mut Vec<Node<'a, 'a>>,
        root_dofs: &mut Vec<(Node<'a, 'a>, usize, f64)>,
    ) -> Result<(), MjcfError> {
        self.check_attrs(c, JOINT_ATTRS);
        let ty = self
            .attr(c, "joint", "type")
            .unwrap_or_else(|| "hinge".into());
        let axis = self
            .vec_n(c, "joint", "axis", 3)?
            .unwrap_or_else(|| vec![0.0, 0.0, 1.0]);
        match ty.as_str() {
            "slide" | "hinge" => {}
            other => {
                let m = format!("joint type `{other}`");
                self.unsupported(c, m);
                return Ok(());
            }
        }
        let is_y = axis[0].abs() < 1e-9 && axis[2].abs() < 1e-9 && axis[1] != 0.0;
        if ty == "hinge" && !is_y {
            // Listed; kept in the tree so that the walk goes on to report all.
            self.unsupported(c, "hinge axis not along ±y (not planar)");
        }
        if ty == "slide" {
            let dir = if axis[1].abs() < 1e-9 && axis[2].abs() < 1e-9 {
                0
            } else if axis[0].abs() < 1e-9 && axis[1].abs() < 1e-9 {
                1
            } else {
                self.unsupported(c, "slide axis not along x or z");
                return Ok(());
            };
            let r = self.num(c, "joint", "ref", 0.0)?;
            root_dofs.push((c, dir, r));
        } else {
            hinges.push(c);
        }
        Ok(())
    }

    /// A body's hinge `h` in body frame `frame`: anchor, axis sign, range, damping,
    /// armature, stiffness and limit softness (gear and ctrl range come from its motor).
    fn hinge(&mut self, h: Node<'a, 'a>, frame: Frame) -> Result<JointDesc, MjcfError> {
        let axis = self
            .vec_n(h, "joint", "axis", 3)?
            .unwrap_or_else(|| vec![0.0, 0.0, 1.0]);
        let limited = self
            .attr(h, "joint", "limited")
            .unwrap_or_else(|| "auto".into());
        let range = self.vec_n(h, "joint", "range", 2)?;
        let range = match (limited.as_str(), range) {
            ("false", _) => None,
            (_, Some(r)) => Some([self.angle(r[0]), self.angle(r[1])]),
            ("true", None) => {
                return Err(self.field_err(h, "range", "limited joint without range"))
            }
            (_, None) => None,
        };
        if self
            .attr(h, "joint", "ref")
            .is_some_and(|r| r.trim() != "0")
        {
            self.unsupported(h, "hinge `ref` other than 0");
        }
        Ok(JointDesc {
            name: h.attribute("name").unwrap_or("joint").to_owned(),
            anchor: frame.apply(self.pos(h, "joint")?),
            axis_y: axis.get(1).copied().unwrap_or(1.0).signum(),
            range,
            damping: self.num(h, "joint", "damping", 0.0)?,
            armature: self.num(h, "joint", "armature", 0.0)?,
            stiffness: self.num(h, "joint", "stiffness", 0.0)?,
            gear: 0.0,
            ctrl_range: [-1.0, 1.0],
            limit_softness: {
                let d = SoftConstraint::LIMIT_DEFAULT;
                let solref = self.vec_n(h, "joint", "solreflimit", 2)?;
                let solimp = self.vec_n(h, "joint", "solimplimit", 3)?;
                SoftConstraint {
                    solref: solref.map(|v| [v[0], v[1]]).unwrap_or(d.solref),
                    solimp: solimp
                        .map(|v| {
                            let mut s = d.solimp;
                            s[..v.len().min(5)].copy_from_slice(&v[..v.len().min(5)]);
                            s
                        })
                        .unwrap_or(d.solimp),
                }
            },
        })
    }

    /// `<actuator>`'s motors: gear and ctrl range onto the joints; every hinge must be
    /// actuated.
    fn motors(
        &mut self,
        actuator: Option<Node<'a, 'a>>,
        bodies: &mut [BodyDesc],
        worldbody: Node<'a, 'a>,
    ) -> Result<(), MjcfError> {
        // Motors: gear and ctrl range onto the joints; every hinge must be actuated.
        if let Some(act) = actuator {
            for m in act.children().filter(Node::is_element) {
                if m.tag_name().name() != "motor" {
                    let msg = format!("actuator <{}> (only <motor>)", m.tag_name().name());
                    self.unsupported(m, msg);
                    continue;
                }
                self.check_attrs(m, MOTOR_ATTRS);
                let jname = m
                    .attribute("joint")
                    .ok_or_else(|| self.field_err(m, "joint", "missing"))?;
                let gear = self.num(m, "motor", "gear", 1.0)?;
                let limited = self
                    .attr(m, "motor", "ctrllimited")
                    .unwrap_or_else(|| "true".into());
                let range = self.vec_n(m, "motor", "ctrlrange", 2)?;
                let ctrl = match (limited.as_str(), range) {
                    ("false", _) => [-1.0, 1.0],
                    (_, Some(r)) => [r[0], r[1]],
                    (_, None) => [-1.0, 1.0],
                };
                let Some(j) = bodies
                    .iter_mut()
                    .filter_map(|b| b.joint.as_mut())
                    .find(|j| j.name == jname)
                else {
                    if !self.unsupported.is_empty() {
                        // Most likely a joint listed as unsupported above (a free or ball
                        // joint): report that list, not a missing name.
                        continue;
                    }
                    return Err(self.field_err(m, "joint", format!("no hinge named `{jname}`")));
                };
                j.gear = gear;
                j.ctrl_range = ctrl;
            }
        }
        for b in bodies.iter() {
            if let Some(j) = &b.joint {
                if j.gear == 0.0 {
                    self.unsupported(
                        worldbody,
                        format!("hinge `{}` has no motor (passive joints)", j.name),
                    );
                }
            }
        }
        Ok(())
    }
}
