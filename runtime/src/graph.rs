//! The robot graph and the per-node observation layout: the one definition that the
//! simulator, the trainer and the controller share.
//!
//! A robot with `J` actuated hinges has `J + 1` graph nodes: node 0 is the torso (the
//! floating base), node `k + 1` is hinge `k`. Edges follow the kinematic tree. Each node
//! reads [`NODE_OBS_DIM`] values, taken from the flat Hopper-v5-style observation
//! `[z, pitch, q₀…q_{J−1}, vx, vz, ω, q̇₀…q̇_{J−1}]` (length `2J + 5`):
//!
//! | node  | slot 0 | slot 1 | slot 2 | slot 3 | slot 4 |
//! |-------|--------|--------|--------|--------|--------|
//! | torso | z      | pitch  | vx     | vz     | ω      |
//! | hinge k | q_k  | q̇_k   | 0      | 0      | 0      |
//!
//! Unused slots are zero. Nothing here allocates or panics on any input.

/// Values per node.
pub const NODE_OBS_DIM: usize = 5;

/// Velocities in the flat observation are clipped to ±this (Gymnasium Hopper-v5's
/// `observation` clips `qvel` to ±10).
pub const VELOCITY_CLIP: f32 = 10.0;

/// Most nodes a graph may have (torso + 15 hinges).
pub const MAX_NODES: usize = 16;

/// Most edges a graph may have (a tree on `MAX_NODES` nodes).
pub const MAX_EDGES: usize = MAX_NODES - 1;

/// What a node stands for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NodeKind {
    /// The floating base.
    Torso,
    /// An actuated hinge.
    Joint,
}

/// The length of the flat observation of a robot with `joints` hinges.
pub const fn flat_obs_len(joints: usize) -> usize {
    2 * joints + 5
}

/// Assembles the flat observation `[z, pitch, q…, vx, vz, ω, q̇…]` from sensor values, with
/// velocities clipped to ±[`VELOCITY_CLIP`]; returns its length, or `None` if `out` is too
/// short or `angles` and `velocities` differ in length.
pub fn assemble_observation(
    base: [f32; 5],
    angles: &[f32],
    velocities: &[f32],
    out: &mut [f32],
) -> Option<usize> {
    let j = angles.len();
    if velocities.len() != j {
        return None;
    }
    let n = flat_obs_len(j);
    let out = out.get_mut(..n)?;
    let clip = |v: f32| v.clamp(-VELOCITY_CLIP, VELOCITY_CLIP);
    let [z, pitch, vx, vz, w] = base;
    *out.get_mut(0)? = z;
    *out.get_mut(1)? = pitch;
    out.get_mut(2..2 + j)?.copy_from_slice(angles);
    *out.get_mut(2 + j)? = clip(vx);
    *out.get_mut(3 + j)? = clip(vz);
    *out.get_mut(4 + j)? = clip(w);
    for (o, v) in out.get_mut(5 + j..)?.iter_mut().zip(velocities) {
        *o = clip(*v);
    }
    Some(n)
}

/// Where sensor frame `frame` of a robot with `joints` hinges lands in the flat observation,
/// the frames in the order a robot sends them: joint `k` < `joints` (angle, velocity), then
/// base pose (z, pitch), base velocity (vx, vz), base rate (pitch rate, and `None`). `None`
/// past the last frame. What a lost frame leaves stale, for link-fault simulation.
pub const fn frame_slots(joints: usize, frame: usize) -> Option<[Option<usize>; 2]> {
    if frame < joints {
        Some([Some(2 + frame), Some(5 + joints + frame)])
    } else if frame == joints {
        Some([Some(0), Some(1)])
    } else if frame == joints + 1 {
        Some([Some(2 + joints), Some(3 + joints)])
    } else if frame == joints + 2 {
        Some([Some(4 + joints), None])
    } else {
        None
    }
}

/// Where the rate of change of each of frame `frame`'s slots (as [`frame_slots`]) is in the
/// flat observation: a joint angle's velocity, the torso height's vertical velocity and the
/// pitch's rate; `None` for a slot that is itself a velocity. `None` past the last frame.
pub const fn frame_rate_slots(joints: usize, frame: usize) -> Option<[Option<usize>; 2]> {
    if frame < joints {
        Some([Some(5 + joints + frame), None])
    } else if frame == joints {
        Some([Some(3 + joints), Some(4 + joints)])
    } else if frame <= joints + 2 {
        Some([None, None])
    } else {
        None
    }
}

/// Extrapolates held frame `frame` of the flat observation `obs` by `dt` (s): each value
/// with a rate ([`frame_rate_slots`]) is advanced by that rate × `dt`, the rest is left as
/// held. What a reading `dt` older than the rest of its set stands for, to first order.
/// Out-of-range slots are skipped.
pub fn advance_frame<T>(obs: &mut [T], joints: usize, frame: usize, dt: T)
where
    T: Copy + core::ops::Add<Output = T> + core::ops::Mul<Output = T>,
{
    let (Some(values), Some(rates)) = (frame_slots(joints, frame), frame_rate_slots(joints, frame))
    else {
        return;
    };
    for (v, r) in values.into_iter().zip(rates) {
        if let (Some(v), Some(r)) = (v, r) {
            let rate = obs.get(r).copied();
            if let (Some(rate), Some(x)) = (rate, obs.get_mut(v)) {
                *x = *x + rate * dt;
            }
        }
    }
}

/// Which flat-observation index fills each slot of `node` (`None` = the slot is zero),
/// for a robot with `joints` hinges. `None` overall if `node` is out of range.
pub fn node_slots(joints: usize, node: usize) -> Option<[Option<usize>; NODE_OBS_DIM]> {
    if node > joints || joints + 1 > MAX_NODES {
        return None;
    }
    // Velocities start after [z, pitch, q₀…q_{J−1}].
    let vel = joints + 2;
    Some(if node == 0 {
        [Some(0), Some(1), Some(vel), Some(vel + 1), Some(vel + 2)]
    } else {
        let k = node - 1;
        [Some(2 + k), Some(vel + 3 + k), None, None, None]
    })
}

/// Lays out a flat observation per node: `out[n]` gets node `n`'s values. Returns the
/// number of nodes written, or `None` if `flat` has the wrong length for `joints` hinges
/// or `out` is too short.
pub fn split_observation<T: Copy + Default>(
    joints: usize,
    flat: &[T],
    out: &mut [[T; NODE_OBS_DIM]],
) -> Option<usize> {
    let nodes = joints + 1;
    if flat.len() != flat_obs_len(joints) || out.len() < nodes || nodes > MAX_NODES {
        return None;
    }
    for (n, row) in out.iter_mut().enumerate().take(nodes) {
        let slots = node_slots(joints, n)?;
        for (v, s) in row.iter_mut().zip(slots) {
            *v = match s {
                Some(i) => *flat.get(i)?,
                None => T::default(),
            };
        }
    }
    Some(nodes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every frame's slots are where `assemble_observation` puts that frame's values, and
    /// the frames cover the observation exactly once.
    #[test]
    fn frame_slots_follow_the_assembled_layout() {
        let joints = 3;
        let angles = [0.1, 0.2, 0.3];
        let vels = [1.1, 1.2, 1.3];
        let base = [5.0, 6.0, 7.0, 8.0, 9.0];
        let mut obs = [0.0f32; 16];
        let n = assemble_observation(base, &angles, &vels, &mut obs).unwrap_or(0);
        let mut covered = [0u8; 16];
        let mut expect = |frame: usize, values: [Option<f32>; 2]| {
            let slots = frame_slots(joints, frame).unwrap_or([None, None]);
            for (slot, v) in slots.iter().zip(values) {
                assert_eq!(slot.is_some(), v.is_some(), "frame {frame}");
                if let (Some(i), Some(v)) = (slot, v) {
                    assert_eq!(obs[*i], v, "frame {frame}");
                    covered[*i] += 1;
                }
            }
        };
        for k in 0..joints {
            expect(k, [Some(angles[k]), Some(vels[k])]);
        }
        expect(joints, [Some(5.0), Some(6.0)]);
        expect(joints + 1, [Some(7.0), Some(8.0)]);
        expect(joints + 2, [Some(9.0), None]);
        assert_eq!(frame_slots(joints, joints + 3), None);
        assert!(covered[..n].iter().all(|&c| c == 1), "{covered:?}");
    }

    /// Each frame's angles and heights move by their own rates; velocities stay held.
    #[test]
    fn advance_frame_moves_each_value_by_its_rate() {
        let joints = 3;
        let angles = [0.1, 0.2, 0.3];
        let vels = [1.0, -2.0, 4.0];
        let base = [1.25, 0.5, 3.0, -1.0, 2.0];
        let mut obs = [0.0f32; 11];
        let n = assemble_observation(base, &angles, &vels, &mut obs).unwrap_or(0);
        assert_eq!(n, 11);
        let before = obs;
        advance_frame(&mut obs, joints, 1, 0.5);
        assert_eq!(obs[3], 0.2 - 1.0);
        advance_frame(&mut obs, joints, joints, 0.5);
        assert_eq!((obs[0], obs[1]), (1.25 - 0.5, 0.5 + 1.0));
        for frame in [joints + 1, joints + 2, joints + 3, 99] {
            advance_frame(&mut obs, joints, frame, 0.5);
        }
        let moved: [usize; 3] = [0, 1, 3];
        for i in 0..11 {
            if !moved.contains(&i) {
                assert_eq!(obs[i], before[i], "slot {i}");
            }
        }
        // A short observation is left alone, never indexed past its end.
        let mut short = [1.0f32; 4];
        advance_frame(&mut short, joints, 0, 1.0);
        assert_eq!(short, [1.0; 4]);
    }

    #[test]
    fn hopper_layout() {
        // Hopper: 3 hinges, flat obs of 11.
        let flat: [f32; 11] = core::array::from_fn(|i| i as f32);
        let mut out = [[0.0f32; NODE_OBS_DIM]; 4];
        assert_eq!(split_observation(3, &flat, &mut out), Some(4));
        assert_eq!(out[0], [0.0, 1.0, 5.0, 6.0, 7.0]);
        assert_eq!(out[1], [2.0, 8.0, 0.0, 0.0, 0.0]);
        assert_eq!(out[3], [4.0, 10.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn rejects_bad_lengths() {
        let mut out = [[0.0f32; NODE_OBS_DIM]; 4];
        assert_eq!(split_observation(3, &[0.0f32; 10], &mut out), None);
        assert_eq!(split_observation(3, &[0.0f32; 11], &mut out[..3]), None);
        assert_eq!(node_slots(3, 4), None);
        assert_eq!(node_slots(40, 0), None);
    }
}
