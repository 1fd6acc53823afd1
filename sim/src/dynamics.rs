//! Rigid-body dynamics of the spiral arm: the inverse dynamics
//! `τ = M(q) q̈ + C(q, q̇) q̇ + g(q)` by the recursive Newton–Euler algorithm, on the same frame
//! recursion as the arm's forward kinematics and analytic Jacobian ([`SpiralArm::link_poses`]).
//!
//! Each link `k` is a solid cylinder of mass `m_k` and radius `ρ_k` along its own `x` axis,
//! from joint `k` to joint `k + 1`: centre of mass `(l_k/2, 0, 0)` in the link frame, inertia
//! about it `diag(m ρ²/2, m(3ρ² + l²)/12, m(3ρ² + l²)/12)`. Gravity is `9.81 m/s²` along world
//! `−z`; the base column does not move. The parameters are tabled in sim/README.md.
//!
//! The algorithm, in world coordinates (`a_k` the axis of joint `k`, `p_k` its position,
//! `c_k` the centre of mass of link `k`, base acceleration `−g` to include gravity):
//! - outward, `k = 1 … 7`: `a_{p_k} = a_{p_{k−1}} + α_{k−1} × r + ω_{k−1} × (ω_{k−1} × r)` with
//!   `r = p_k − p_{k−1}`; `ω_k = ω_{k−1} + a_k q̇_k`; `α_k = α_{k−1} + a_k q̈_k + ω_{k−1} × a_k q̇_k`;
//!   `a_{c_k} = a_{p_k} + α_k × (c_k − p_k) + ω_k × (ω_k × (c_k − p_k))`;
//!   `F_k = m_k a_{c_k}`, `N_k = I_k α_k + ω_k × I_k ω_k` (`I_k` rotated into the world);
//! - inward, `k = 7 … 1`: `f_k = F_k + f_{k+1}`,
//!   `n_k = N_k + n_{k+1} + (c_k − p_k) × F_k + (p_{k+1} − p_k) × f_{k+1}`, `τ_k = a_k · n_k`.

use glam::{DMat3, DVec3};

use crate::plants::SpiralArm;

/// Gravitational acceleration, m/s², along world `−z`.
pub const GRAVITY: f64 = 9.81;

/// The mass properties of one link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkInertia {
    /// Mass, kg.
    pub mass: f64,
    /// Centre of mass in the link frame, m.
    pub com: DVec3,
    /// Inertia about the centre of mass in the link frame, kg·m².
    pub inertia: DMat3,
}

impl LinkInertia {
    /// A solid cylinder of mass `mass`, length `length` and radius `radius` along the link's
    /// `x` axis, starting at the link's origin.
    pub fn cylinder(mass: f64, length: f64, radius: f64) -> Self {
        let axial = 0.5 * mass * radius * radius;
        let across = mass * (3.0 * radius * radius + length * length) / 12.0;
        Self {
            mass,
            com: DVec3::new(0.5 * length, 0.0, 0.0),
            inertia: DMat3::from_diagonal(DVec3::new(axial, across, across)),
        }
    }
}

/// The spiral arm with mass properties: its inverse dynamics and energies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmDynamics {
    /// The kinematics.
    pub arm: SpiralArm,
    /// Link `k`'s mass properties.
    pub links: [LinkInertia; 7],
    /// Gravity vector, world frame, m/s².
    pub gravity: DVec3,
}

/// Masses of the standard arm's links, kg (heaviest at the base).
pub const STANDARD_MASSES: [f64; 7] = [2.0, 1.7, 1.4, 1.1, 0.9, 0.7, 0.5];
/// Radii of the standard arm's links, m.
pub const STANDARD_RADII: [f64; 7] = [0.045, 0.04, 0.04, 0.035, 0.03, 0.03, 0.025];

/// Velocities and accelerations of one outward pass.
struct Motion {
    omega: [DVec3; 7],
    alpha: [DVec3; 7],
    /// Linear acceleration of each link's centre of mass.
    acc_com: [DVec3; 7],
    /// Linear velocity of each joint origin.
    vel_joint: [DVec3; 7],
}

impl ArmDynamics {
    /// [`SpiralArm::standard`] with [`STANDARD_MASSES`] and [`STANDARD_RADII`] (cylinders) and
    /// gravity.
    pub fn standard() -> Self {
        let arm = SpiralArm::standard();
        let mut links = [LinkInertia::cylinder(1.0, 0.1, 0.01); 7];
        for (k, l) in links.iter_mut().enumerate() {
            *l = LinkInertia::cylinder(STANDARD_MASSES[k], arm.links[k], STANDARD_RADII[k]);
        }
        Self {
            arm,
            links,
            gravity: DVec3::new(0.0, 0.0, -GRAVITY),
        }
    }

    /// World positions of the centres of mass at `q`.
    pub fn centres_of_mass(&self, q: &[f64; 7]) -> [DVec3; 7] {
        let poses = self.arm.link_poses(q);
        let mut c = [DVec3::ZERO; 7];
        for k in 0..7 {
            c[k] = poses.joints[k] + poses.rotations[k] * self.links[k].com;
        }
        c
    }

    fn outward(&self, q: &[f64; 7], qd: &[f64; 7], qdd: &[f64; 7], base_acc: DVec3) -> Motion {
        let poses = self.arm.link_poses(q);
        let mut m = Motion {
            omega: [DVec3::ZERO; 7],
            alpha: [DVec3::ZERO; 7],
            acc_com: [DVec3::ZERO; 7],
            vel_joint: [DVec3::ZERO; 7],
        };
        let (mut w, mut a, mut acc, mut vel) = (DVec3::ZERO, DVec3::ZERO, base_acc, DVec3::ZERO);
        for k in 0..7 {
            if k > 0 {
                let r = poses.joints[k] - poses.joints[k - 1];
                acc += a.cross(r) + w.cross(w.cross(r));
                vel += w.cross(r);
            }
            let axis = poses.axes[k];
            let spin = axis * qd[k];
            a += axis * qdd[k] + w.cross(spin);
            w += spin;
            let rc = poses.rotations[k] * self.links[k].com;
            m.omega[k] = w;
            m.alpha[k] = a;
            m.acc_com[k] = acc + a.cross(rc) + w.cross(w.cross(rc));
            m.vel_joint[k] = vel;
        }
        m
    }

    /// Joint torques `τ = M(q) q̈ + C(q, q̇) q̇ + g(q)` (recursive Newton–Euler, module docs).
    pub fn inverse_dynamics(&self, q: &[f64; 7], qd: &[f64; 7], qdd: &[f64; 7]) -> [f64; 7] {
        let poses = self.arm.link_poses(q);
        let m = self.outward(q, qd, qdd, -self.gravity);
        let (mut f, mut n) = (DVec3::ZERO, DVec3::ZERO);
        let mut next = poses.end;
        let mut tau = [0.0; 7];
        for k in (0..7).rev() {
            let link = &self.links[k];
            let rot = poses.rotations[k];
            let inertia = rot * link.inertia * rot.transpose();
            let big_f = link.mass * m.acc_com[k];
            let big_n = inertia * m.alpha[k] + m.omega[k].cross(inertia * m.omega[k]);
            let rc = rot * link.com;
            let p = poses.joints[k];
            n = big_n + n + rc.cross(big_f) + (next - p).cross(f);
            f = big_f + f;
            tau[k] = poses.axes[k].dot(n);
            next = p;
        }
        tau
    }

    /// The end-effector velocity from the outward pass's velocity recursion (for checking it
    /// against the analytic Jacobian, `J(q) q̇`).
    pub fn end_effector_velocity(&self, q: &[f64; 7], qd: &[f64; 7]) -> DVec3 {
        let poses = self.arm.link_poses(q);
        let m = self.outward(q, qd, &[0.0; 7], DVec3::ZERO);
        m.vel_joint[6] + m.omega[6].cross(poses.end - poses.joints[6])
    }

    /// Potential energy `V(q) = −Σ m_k gᵀ c_k(q)`, J.
    pub fn potential_energy(&self, q: &[f64; 7]) -> f64 {
        let c = self.centres_of_mass(q);
        (0..7)
            .map(|k| -self.links[k].mass * self.gravity.dot(c[k]))
            .sum()
    }
}

#[cfg(test)]
mod unit {
    use super::*;

    const Q: [f64; 7] = [0.3, -0.7, 1.1, 0.2, -0.4, 0.9, -1.3];
    const QD: [f64; 7] = [0.5, -0.2, 0.8, -0.6, 0.3, 0.9, -0.4];
    const QDD: [f64; 7] = [-0.3, 0.7, 0.1, 0.4, -0.9, 0.2, 0.6];

    fn shifted(q: &[f64; 7], d: &[f64; 7], s: f64) -> [f64; 7] {
        let mut out = *q;
        for k in 0..7 {
            out[k] += s * d[k];
        }
        out
    }

    /// Kinetic energy from the kinematics alone: centre-of-mass velocities by central
    /// differences of their positions along `q̇`, angular velocities `Σ_{j≤k} a_j q̇_j`.
    fn kinetic_energy(d: &ArmDynamics, q: &[f64; 7], qd: &[f64; 7]) -> f64 {
        let h = 1e-6;
        let (cp, cm) = (
            d.centres_of_mass(&shifted(q, qd, h)),
            d.centres_of_mass(&shifted(q, qd, -h)),
        );
        let poses = d.arm.link_poses(q);
        let mut w = DVec3::ZERO;
        let mut t = 0.0;
        for k in 0..7 {
            w += poses.axes[k] * qd[k];
            let v = (cp[k] - cm[k]) / (2.0 * h);
            let rot = poses.rotations[k];
            let inertia = rot * d.links[k].inertia * rot.transpose();
            t += 0.5 * d.links[k].mass * v.length_squared() + 0.5 * w.dot(inertia * w);
        }
        t
    }

    fn unit_vec(i: usize) -> [f64; 7] {
        let mut e = [0.0; 7];
        e[i] = 1.0;
        e
    }

    /// `M(q)` from the Hessian of the kinetic energy in `q̇` (by polarisation: `T` is a
    /// quadratic form in `q̇`).
    fn mass_matrix_lagrange(d: &ArmDynamics, q: &[f64; 7]) -> [[f64; 7]; 7] {
        let mut m = [[0.0; 7]; 7];
        for i in 0..7 {
            for j in 0..7 {
                let mut eij = unit_vec(i);
                eij[j] += 1.0;
                m[i][j] = if i == j {
                    2.0 * kinetic_energy(d, q, &unit_vec(i))
                } else {
                    kinetic_energy(d, q, &eij)
                        - kinetic_energy(d, q, &unit_vec(i))
                        - kinetic_energy(d, q, &unit_vec(j))
                };
            }
        }
        m
    }

    #[test]
    fn mass_matrix_is_the_hessian_of_the_kinetic_energy() {
        let no_gravity = ArmDynamics {
            gravity: DVec3::ZERO,
            ..ArmDynamics::standard()
        };
        for q in [Q, [0.0; 7], shifted(&Q, &QDD, 1.7)] {
            let want = mass_matrix_lagrange(&no_gravity, &q);
            for j in 0..7 {
                let col = no_gravity.inverse_dynamics(&q, &[0.0; 7], &unit_vec(j));
                for i in 0..7 {
                    assert!(
                        (col[i] - want[i][j]).abs() < 1e-6 * (1.0 + want[i][j].abs()),
                        "M[{i}][{j}]: RNEA {} vs Lagrangian {}",
                        col[i],
                        want[i][j]
                    );
                }
            }
        }
    }

    #[test]
    fn gravity_torque_is_the_gradient_of_the_potential() {
        let d = ArmDynamics::standard();
        for q in [Q, [0.0; 7], shifted(&Q, &QD, -2.1)] {
            let tau = d.inverse_dynamics(&q, &[0.0; 7], &[0.0; 7]);
            let h = 1e-6;
            for i in 0..7 {
                let e = unit_vec(i);
                let fd = (d.potential_energy(&shifted(&q, &e, h))
                    - d.potential_energy(&shifted(&q, &e, -h)))
                    / (2.0 * h);
                assert!(
                    (tau[i] - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                    "g[{i}]: {} vs {fd}",
                    tau[i]
                );
            }
        }
    }

    #[test]
    fn full_torque_satisfies_the_euler_lagrange_equations() {
        // τ = d/dt(∂T/∂q̇) − ∂T/∂q + ∂V/∂q = M q̈ + Ṁ q̇ − ∂T/∂q + g, every term from the
        // energies by finite differences.
        let d = ArmDynamics::standard();
        let no_gravity = ArmDynamics {
            gravity: DVec3::ZERO,
            ..d
        };
        let tau = d.inverse_dynamics(&Q, &QD, &QDD);
        let h = 1e-4;
        let m = mass_matrix_lagrange(&no_gravity, &Q);
        let (mp, mm) = (
            mass_matrix_lagrange(&no_gravity, &shifted(&Q, &QD, h)),
            mass_matrix_lagrange(&no_gravity, &shifted(&Q, &QD, -h)),
        );
        let g = d.inverse_dynamics(&Q, &[0.0; 7], &[0.0; 7]);
        for i in 0..7 {
            let e = unit_vec(i);
            let dt_dq = (kinetic_energy(&d, &shifted(&Q, &e, h), &QD)
                - kinetic_energy(&d, &shifted(&Q, &e, -h), &QD))
                / (2.0 * h);
            let mut want = g[i] - dt_dq;
            for j in 0..7 {
                want += m[i][j] * QDD[j] + (mp[i][j] - mm[i][j]) / (2.0 * h) * QD[j];
            }
            assert!(
                (tau[i] - want).abs() < 1e-5 * (1.0 + want.abs()),
                "τ[{i}]: {} vs {want}",
                tau[i]
            );
        }
    }

    #[test]
    fn velocity_recursion_matches_the_analytic_jacobian() {
        let d = ArmDynamics::standard();
        for q in [Q, [0.0; 7]] {
            let j = d.arm.jacobian(&q);
            let v = d.end_effector_velocity(&q, &QD);
            for (r, got) in [v.x, v.y, v.z].iter().enumerate() {
                let want: f64 = (0..7).map(|k| j[r * 7 + k] * QD[k]).sum();
                assert!((got - want).abs() < 1e-12, "v[{r}]: {got} vs {want}");
            }
        }
        // And the recursion's geometry is the kinematics': the centres of mass lie halfway
        // along the links that forward kinematics chains.
        let poses = d.arm.link_poses(&Q);
        let c = d.centres_of_mass(&Q);
        for k in 0..6 {
            let mid = 0.5 * (poses.joints[k] + poses.joints[k + 1]);
            assert!((c[k] - mid).length() < 1e-12);
        }
        assert!((c[6] - 0.5 * (poses.joints[6] + d.arm.fk(&Q))).length() < 1e-12);
    }
}
