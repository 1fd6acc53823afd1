//! The two plants of Section IV, with analytic kinematics the learner never sees.
//!
//! - [`Mecanum`]: a mecanum-wheeled platform. Input: wheel velocities
//!   `[v_FL, v_FR, v_RL, v_RR]`; output: body velocities `[v_x, v_y, v_θ]`. Eq. 20 gives wheels
//!   from body velocities, `w = A v`; the plant applies its pseudo-inverse,
//!   `v = A⁺ w = Aᵀ w / 4` (the columns of `A` are orthogonal with squared norm 4).
//! - [`SpiralArm`]: a 7-DOF manipulator with eight links whose joint axes twist progressively
//!   along the chain, so that at `q = 0` it coils like a helix. Input: the seven joint angles;
//!   output: the end-effector position. Geometry in [`SpiralArm::standard`] and sim/README.md.

use glam::{DMat3, DVec3};

/// Eq. 20: `A` maps body velocity `[v_x, v_y, v_θ]` to wheel velocities `[FL, FR, RL, RR]`.
pub const MECANUM_A: [[f64; 3]; 4] = [
    [1.0, -1.0, 1.0],
    [1.0, 1.0, 1.0],
    [-1.0, -1.0, 1.0],
    [-1.0, 1.0, 1.0],
];

/// A mecanum-wheeled robot on the plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mecanum {
    /// Pose `(x, y, θ)` in the world frame (m, m, rad).
    pub pose: DVec3,
    /// Integration step, s.
    pub dt: f64,
    /// Wheel radius relative to the nominal one (1: Eq. 20 as written); the body velocity
    /// scales with it (a plant change, `wheel-radius:F`).
    pub wheel_radius: f64,
}

impl Default for Mecanum {
    fn default() -> Self {
        Self {
            pose: DVec3::ZERO,
            dt: 0.1,
            wheel_radius: 1.0,
        }
    }
}

impl Mecanum {
    /// True body velocity `[v_x, v_y, v_θ] = A⁺ w = Aᵀ w / 4` for wheel velocities `w`.
    pub fn body_velocity(w: &[f64; 4]) -> [f64; 3] {
        let mut v = [0.0; 3];
        for (c, vc) in v.iter_mut().enumerate() {
            *vc = (0..4).map(|r| MECANUM_A[r][c] * w[r]).sum::<f64>() / 4.0;
        }
        v
    }

    /// The analytic Jacobian `∂v/∂w = Aᵀ / 4`, `3 × 4` row-major.
    pub fn jacobian() -> [f64; 12] {
        let mut j = [0.0; 12];
        for r in 0..3 {
            for c in 0..4 {
                j[r * 4 + c] = MECANUM_A[c][r] / 4.0;
            }
        }
        j
    }

    /// Apply wheel velocities `w` for one step: integrate the true body velocity, rotated into
    /// the world frame, over `dt` (explicit Euler). Returns the true body velocity.
    pub fn step(&mut self, w: &[f64; 4]) -> [f64; 3] {
        let v = Self::body_velocity(w).map(|c| c * self.wheel_radius);
        let (s, c) = self.pose.z.sin_cos();
        self.pose.x += (c * v[0] - s * v[1]) * self.dt;
        self.pose.y += (s * v[0] + c * v[1]) * self.dt;
        self.pose.z += v[2] * self.dt;
        v
    }
}

/// The world-frame pose of every link of a [`SpiralArm`] (see [`SpiralArm::link_poses`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkPoses {
    /// Position of joint `k` (the origin of link `k`).
    pub joints: [DVec3; 7],
    /// Axis of joint `k`, unit length.
    pub axes: [DVec3; 7],
    /// Orientation of link `k` (its `x` axis along the link).
    pub rotations: [DMat3; 7],
    /// End-effector position (the far end of link 7).
    pub end: DVec3,
}

/// A 7-DOF spiral manipulator: a base column, then seven revolute joints each followed by a
/// link. Joint `k` rotates about its local `z`; each joint frame carries a fixed bend `β_k`
/// about `z` and the link frame a fixed twist `α_k` about the link (`x`) axis, so with all
/// joints at zero the chain bends and twists by the same amounts at every joint: a helix.
///
/// Frame recursion (world frame `R = I`, `p = (0, 0, base)`), for `k = 1 … 7`:
/// joint axis `a_k = R ẑ` at `p_k = p`; `R ← R Rz(q_k + β_k)`; `p ← p + R (l_k, 0, 0)`;
/// `R ← R Rx(α_k)`. The end effector is the final `p`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpiralArm {
    /// Height of the base column (link 0), m.
    pub base: f64,
    /// Link lengths `l_1 … l_7`, m.
    pub links: [f64; 7],
    /// Fixed bend `β_k` added to joint `k`'s angle, rad.
    pub bend: [f64; 7],
    /// Fixed twist `α_k` about link `k`'s axis, rad.
    pub twist: [f64; 7],
}

impl SpiralArm {
    /// The geometry used in the experiments (sim/README.md): base 0.10 m, links 0.16 … 0.09 m
    /// (reach 1.0 m), bend 0.5 rad and twist 0.6 rad at every joint.
    pub fn standard() -> Self {
        Self {
            base: 0.10,
            links: [0.16, 0.15, 0.14, 0.13, 0.12, 0.11, 0.09],
            bend: [0.5; 7],
            twist: [0.6; 7],
        }
    }

    /// Joint positions, joint axes (world frame) and the end-effector position at `q`.
    pub fn frames(&self, q: &[f64; 7]) -> ([DVec3; 7], [DVec3; 7], DVec3) {
        let poses = self.link_poses(q);
        (poses.joints, poses.axes, poses.end)
    }

    /// The frame recursion of the type docs, keeping every link's orientation: link `k` is
    /// the body between joint `k` and joint `k + 1` (or the end effector), and its frame is
    /// the joint frame turned by `q_k + β_k` (its `x` axis runs along the link).
    pub fn link_poses(&self, q: &[f64; 7]) -> LinkPoses {
        let mut r = DMat3::IDENTITY;
        let mut p = DVec3::new(0.0, 0.0, self.base);
        let mut out = LinkPoses {
            joints: [DVec3::ZERO; 7],
            axes: [DVec3::ZERO; 7],
            rotations: [DMat3::IDENTITY; 7],
            end: p,
        };
        for k in 0..7 {
            out.joints[k] = p;
            out.axes[k] = r * DVec3::Z;
            r *= DMat3::from_rotation_z(q[k] + self.bend[k]);
            out.rotations[k] = r;
            p += r * DVec3::new(self.links[k], 0.0, 0.0);
            r *= DMat3::from_rotation_x(self.twist[k]);
        }
        out.end = p;
        out
    }

    /// Forward kinematics: the end-effector position.
    pub fn fk(&self, q: &[f64; 7]) -> DVec3 {
        self.frames(q).2
    }

    /// The analytic Jacobian `∂p/∂q`, `3 × 7` row-major: column `k` is `a_k × (p − p_k)`.
    pub fn jacobian(&self, q: &[f64; 7]) -> [f64; 21] {
        let (joints, axes, ee) = self.frames(q);
        let mut j = [0.0; 21];
        for k in 0..7 {
            let c = axes[k].cross(ee - joints[k]);
            j[k] = c.x;
            j[7 + k] = c.y;
            j[14 + k] = c.z;
        }
        j
    }

    /// Total reach: base plus all links, m.
    pub fn reach(&self) -> f64 {
        self.base + self.links.iter().sum::<f64>()
    }
}

#[cfg(test)]
mod unit {
    use super::*;

    fn close(a: DVec3, b: DVec3) -> bool {
        (a - b).length() < 1e-12
    }

    #[test]
    fn arm_fk_matches_hand_computed_poses() {
        let arm = SpiralArm::standard();
        let l = arm.links;
        let sum6: f64 = l[..6].iter().sum();
        // Cancel every bend: all links lie along world x whatever the twists (Rx keeps x).
        let straight = arm.bend.map(|b| -b);
        assert!(close(
            arm.fk(&straight),
            DVec3::new(sum6 + l[6], 0.0, arm.base)
        ));
        // Same, with the base joint turned by 90°: the chain lies along world y.
        let mut turned = straight;
        turned[0] += std::f64::consts::FRAC_PI_2;
        assert!(close(
            arm.fk(&turned),
            DVec3::new(0.0, sum6 + l[6], arm.base)
        ));
        // Straight chain, last joint turned by 90° about its own axis. After six twists of α
        // the last joint's z axis is Rx(6α)ẑ, so the last link points along Rx(6α)ŷ.
        let mut last = straight;
        last[6] += std::f64::consts::FRAC_PI_2;
        let a6 = 6.0 * arm.twist[0];
        let want = DVec3::new(sum6, l[6] * a6.cos(), arm.base + l[6] * a6.sin());
        assert!(close(arm.fk(&last), want), "{} vs {want}", arm.fk(&last));
        // The reach is 1.0 m and the arm coils at q = 0 (much shorter than its reach).
        assert!((arm.reach() - 1.0).abs() < 1e-12);
        assert!(arm.fk(&[0.0; 7]).length() < 0.8 * arm.reach());
    }

    #[test]
    fn arm_jacobian_matches_finite_differences() {
        let arm = SpiralArm::standard();
        let q = [0.3, -0.7, 1.1, 0.2, -0.4, 0.9, -1.3];
        let j = arm.jacobian(&q);
        let h = 1e-6;
        for k in 0..7 {
            let (mut qp, mut qm) = (q, q);
            qp[k] += h;
            qm[k] -= h;
            let fd = (arm.fk(&qp) - arm.fk(&qm)) / (2.0 * h);
            for (r, want) in [fd.x, fd.y, fd.z].iter().enumerate() {
                assert!((j[r * 7 + k] - want).abs() < 1e-8, "J[{r}][{k}]");
            }
        }
    }

    #[test]
    fn mecanum_applies_the_pseudo_inverse_of_eq_20() {
        // Round trip: wheels = A v, then the plant recovers v exactly.
        let v = [0.3, -0.2, 0.5];
        let w: Vec<f64> = MECANUM_A
            .iter()
            .map(|row| row.iter().zip(&v).map(|(a, b)| a * b).sum())
            .collect();
        let back = Mecanum::body_velocity(&[w[0], w[1], w[2], w[3]]);
        for c in 0..3 {
            assert!((back[c] - v[c]).abs() < 1e-15);
        }
        // All wheels forward: pure rotation (Eq. 20's third column is all ones).
        assert_eq!(Mecanum::body_velocity(&[1.0; 4]), [0.0, 0.0, 1.0]);
        // Integration: 1 m/s forward at θ = π/2 moves along world y.
        let mut m = Mecanum {
            pose: DVec3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            dt: 0.1,
            wheel_radius: 1.0,
        };
        m.step(&[1.0, 1.0, -1.0, -1.0]);
        assert!((m.pose - DVec3::new(0.0, 0.1, std::f64::consts::FRAC_PI_2)).length() < 1e-12);
    }
}
