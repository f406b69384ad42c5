//! MuJoCo's soft-constraint model, shared by joint limits and ground contacts.
//!
//! A soft constraint with distance `r` (negative = violated) and rate `u` pulls the
//! constrained acceleration towards the reference `a_ref = −b·u − k·d(r)·r`, blended with the
//! unconstrained acceleration `a₀` by the impedance `d ∈ (0, 1)`: the force solves
//! `(A + R) f = a_ref − a₀` with `R = (1 − d)/d · A`. `solref = [timeconst, dampratio]` sets
//! `k` and `b`; `solimp = [d0, dwidth, width, midpoint, power]` sets `d(r)`. See MuJoCo's
//! documentation, "Computation → Soft constraints". This module owns only the formulas.

/// MuJoCo's `solref` and `solimp` of one constraint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SoftConstraint {
    /// `[timeconst, dampratio]`.
    pub solref: [f64; 2],
    /// `[d0, dwidth, width, midpoint, power]`.
    pub solimp: [f64; 5],
}

impl SoftConstraint {
    /// MuJoCo's joint-limit defaults: `solref = [0.02, 1]`, `solimp = [0.9, 0.95, 0.001, 0.5, 2]`.
    pub const LIMIT_DEFAULT: SoftConstraint = SoftConstraint {
        solref: [0.02, 1.0],
        solimp: [0.9, 0.95, 0.001, 0.5, 2.0],
    };

    /// The impedance `d(r)` for a distance `r`.
    pub fn impedance(&self, r: f64) -> f64 {
        let [d0, dwidth, width, mid, power] = self.solimp;
        let x = if width > 0.0 {
            (r.abs() / width).min(1.0)
        } else {
            1.0
        };
        // MuJoCo's default power is 2: spare the two `powf` calls then (hot path).
        let pow = |b: f64, e: f64| {
            if e == 2.0 {
                b * b
            } else if e == 1.0 {
                b
            } else {
                b.powf(e)
            }
        };
        let y = if x >= 1.0 {
            1.0
        } else if x <= mid {
            pow(x, power) / pow(mid, power - 1.0)
        } else {
            1.0 - pow(1.0 - x, power) / pow(1.0 - mid, power - 1.0)
        };
        (d0 + y * (dwidth - d0)).clamp(1e-4, 0.9999)
    }

    /// Spring and damper gains `(k, b)` of the reference acceleration
    /// (MuJoCo clamps the time constant to at least two time steps).
    pub fn gains(&self, dt: f64) -> (f64, f64) {
        let dmax = self.solimp[1].clamp(1e-4, 0.9999);
        let tc = self.solref[0].max(2.0 * dt);
        let zeta = self.solref[1];
        (
            1.0 / (dmax * dmax * tc * tc * zeta * zeta),
            2.0 / (dmax * tc),
        )
    }

    /// The reference acceleration at distance `r` and rate `u`.
    pub fn reference(&self, r: f64, u: f64, dt: f64) -> f64 {
        let (k, b) = self.gains(dt);
        -b * u - k * self.impedance(r) * r
    }

    /// The regulariser `R = (1 − d)/d · w` at distance `r`, where `w` is MuJoCo's
    /// `diagApprox` of the constraint (an inverse inertia at the reference pose).
    pub fn regulariser(&self, r: f64, w: f64) -> f64 {
        let d = self.impedance(r);
        ((1.0 - d) / d * w).max(1e-15)
    }

    /// The force of a single one-sided constraint: `max(0, (a_ref − a₀) / (A + R))`.
    pub fn force(&self, r: f64, u: f64, a0: f64, a: f64, w: f64, dt: f64) -> f64 {
        ((self.reference(r, u, dt) - a0) / (a + self.regulariser(r, w))).max(0.0)
    }

    /// One RK4 step, of length `dt`, of a single one-sided constraint's dynamics in
    /// constraint space (`r`, `u`), with unconstrained acceleration `a0`, inverse inertia
    /// `a` and `diagApprox` `w`; the constraint acts at the stages where `r < 0`, as MuJoCo's
    /// RK4 integrator re-evaluates it. Returns the rate and the distance at the end of the
    /// step: a stiff limit is not crossed at constant speed, so the distance is RK4's too.
    pub fn rk4_step(&self, r: f64, u: f64, a0: f64, a: f64, w: f64, dt: f64) -> (f64, f64) {
        let acc = |r: f64, u: f64| -> f64 {
            if r >= 0.0 {
                return a0;
            }
            a0 + a * self.force(r, u, a0, a, w, dt)
        };
        let k1u = acc(r, u);
        let k1r = u;
        let k2u = acc(r + 0.5 * dt * k1r, u + 0.5 * dt * k1u);
        let k2r = u + 0.5 * dt * k1u;
        let k3u = acc(r + 0.5 * dt * k2r, u + 0.5 * dt * k2u);
        let k3r = u + 0.5 * dt * k2u;
        let k4r = u + dt * k3u;
        let k4u = acc(r + dt * k3r, k4r);
        (
            u + dt / 6.0 * (k1u + 2.0 * k2u + 2.0 * k3u + k4u),
            r + dt / 6.0 * (k1r + 2.0 * k2r + 2.0 * k3r + k4r),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impedance_follows_solimp() {
        let s = SoftConstraint::LIMIT_DEFAULT;
        assert!((s.impedance(0.0) - 0.9).abs() < 1e-12);
        assert!((s.impedance(-0.001) - 0.95).abs() < 1e-12);
        assert!((s.impedance(-0.0005) - 0.925).abs() < 1e-12);
        let c = SoftConstraint {
            solref: [0.02, 1.0],
            solimp: [0.8, 0.8, 0.01, 0.5, 2.0],
        };
        assert!((c.impedance(-0.003) - 0.8).abs() < 1e-12);
    }

    #[test]
    fn gains_are_critically_damped_for_dampratio_one() {
        let (k, b) = SoftConstraint::LIMIT_DEFAULT.gains(0.002);
        assert!((b * b - 4.0 * k).abs() < 1e-6 * k);
    }

    #[test]
    fn rk4_free_motion_when_never_violated() {
        let s = SoftConstraint::LIMIT_DEFAULT;
        let (u, r) = s.rk4_step(1.0, 0.5, 2.0, 1.0, 1.0, 0.002);
        assert!((u - (0.5 + 2.0 * 0.002)).abs() < 1e-12);
        // Constant acceleration: RK4's distance is exact.
        assert!((r - (1.0 + 0.5 * 0.002 + 0.5 * 2.0 * 0.002 * 0.002)).abs() < 1e-12);
    }

    #[test]
    fn rk4_stops_penetration() {
        let s = SoftConstraint::LIMIT_DEFAULT;
        // Moving into a violated limit with a large push: the rate is driven back up.
        let (u, r) = s.rk4_step(-0.002, -0.5, -50.0, 1.0, 1.0, 0.002);
        assert!(u > -0.5);
        // ... and it sinks in less than it would at its starting rate.
        assert!(r > -0.002 - 0.5 * 0.002);
    }
}
