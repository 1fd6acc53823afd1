//! A fleet: K simulated robots, each with its own seed, goal and client, closing their own
//! loops at a fixed rate through a learner service at the same time: one model shared by all
//! (the robots that start later find it already trained by the others), or one model per
//! robot (the baseline).
//!
//! [`FleetConfig::robot`] gives robot `k` of run `r` its stream settings (seed `seed + r·K + k`,
//! a goal of its own from [`goal_for`]); [`robot`] is one robot's life: reset its model if told
//! to, meet the others at the [`Gate`] (so every robot's clock starts from the same instant,
//! and none runs if one failed to connect), wait `k · stagger`, then run
//! [`crate::stream::closed_loop`] until its goal or its budget. The caller runs each robot on
//! its own thread with its own client ([`crate::remote::Remote`], either transport): to the
//! service K threads with K clients are K robots (K stream ids, K iceoryx2 nodes or K Zenoh
//! sessions, each its own TCP connection), as K processes would be.

use std::sync::{Condvar, Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::control::Task;
use crate::remote::Remote;
use crate::runner::Until;
use crate::stream::{closed_loop, StreamConfig, StreamResult};
use crate::Plant;

/// Settings of a fleet run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FleetConfig {
    /// The plant every robot is.
    pub plant: Plant,
    /// K, the number of robots.
    pub robots: usize,
    /// Iterations per second of every robot.
    pub rate_hz: f64,
    /// Base seed: robot `k` of run `r` has `seed + r·K + k`.
    pub seed: u64,
    /// Robot `k` starts `k · stagger` after robot 0.
    pub stagger: Duration,
    /// Each robot's iteration budget.
    pub max_iterations: usize,
    /// Per-call timeout of the Jacobian query.
    pub timeout: Duration,
    /// How long before each deadline the scheduler stops sleeping and yields.
    pub spin: Duration,
}

impl FleetConfig {
    /// Robot `k`'s seed in run `run`.
    pub fn seed_of(&self, run: usize, k: usize) -> u64 {
        self.seed
            .wrapping_add((run as u64).wrapping_mul(self.robots as u64))
            .wrapping_add(k as u64)
    }

    /// Robot `k`'s stream settings in run `run`: its seed and its goal ([`goal_for`]), until
    /// that goal or the budget.
    pub fn robot(&self, run: usize, k: usize) -> StreamConfig {
        let seed = self.seed_of(run, k);
        StreamConfig {
            plant: self.plant,
            rate_hz: self.rate_hz,
            until: Until::Goal {
                max_iterations: self.max_iterations,
            },
            seed,
            goal: Some(goal_for(self.plant, seed)),
            timeout: self.timeout,
            spin: self.spin,
            change: None,
        }
    }
}

/// A robot's own goal for its seed: for the mecanum robot a pose as far from the start as the
/// paper's (10 m) in a seeded random direction with a seeded random heading, so every robot's
/// task is as long as the paper's but none is the same; for the arm the seeded random reachable
/// goal of [`Plant::task`].
pub fn goal_for(plant: Plant, seed: u64) -> DVec3 {
    match plant {
        Plant::Mecanum => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xf1ee_7000_0000_0001);
            let phi = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let heading = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            DVec3::new(10.0 * phi.cos(), 10.0 * phi.sin(), heading)
        }
        Plant::Arm => plant.task(seed, None).goal(),
    }
}

/// Where the robots of one run meet before they start: once all K have arrived, either every
/// one got ready (each gets the common start instant) or one did not (none runs).
#[derive(Debug)]
pub struct Gate {
    robots: usize,
    // (arrived, any failed)
    state: Mutex<(usize, bool)>,
    all_in: Condvar,
    start: OnceLock<Instant>,
}

impl Gate {
    /// A gate for `robots` robots.
    pub fn new(robots: usize) -> Self {
        Self {
            robots,
            state: Mutex::new((0, false)),
            all_in: Condvar::new(),
            start: OnceLock::new(),
        }
    }

    /// A robot's ticket: it arrives once, by [`Ticket::arrive`], or not ready when it is
    /// dropped before (an error or a panic on the way), so the others never wait in vain.
    pub fn ticket(&self) -> Ticket<'_> {
        Ticket { gate: Some(self) }
    }

    /// Arrive (`ready`: whether this robot can run) and wait for the others. Returns the
    /// common start instant if all were ready; `None` as soon as one was not (the robots
    /// waiting are released at once, and a robot that is not ready never waits, so a ticket
    /// that was never handed out cannot hold anyone).
    fn arrive(&self, ready: bool) -> Option<Instant> {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        s.0 += 1;
        s.1 |= !ready;
        if s.0 >= self.robots || s.1 {
            self.all_in.notify_all();
        }
        while s.0 < self.robots && !s.1 {
            s = self.all_in.wait(s).unwrap_or_else(PoisonError::into_inner);
        }
        let failed = s.1;
        drop(s);
        (!failed).then(|| *self.start.get_or_init(Instant::now))
    }
}

/// One robot's place at a [`Gate`].
#[derive(Debug)]
pub struct Ticket<'a> {
    gate: Option<&'a Gate>,
}

impl Ticket<'_> {
    /// Arrive (`ready`: whether this robot can run) and wait for the others; the common start
    /// instant if all were ready.
    pub fn arrive(mut self, ready: bool) -> Option<Instant> {
        self.gate.take().and_then(|g| g.arrive(ready))
    }
}

impl Drop for Ticket<'_> {
    fn drop(&mut self) {
        if let Some(g) = self.gate.take() {
            g.arrive(false);
        }
    }
}

/// One robot's run.
#[derive(Debug)]
pub struct RobotRun {
    /// Its index `k`.
    pub robot: usize,
    /// Its settings (seed, goal).
    pub cfg: StreamConfig,
    /// When it started after the common start instant (`k · stagger`, plus scheduling).
    pub started_after: Duration,
    /// The service's wait mode, as the service reported it.
    pub service_wait: String,
    /// Its closed loop.
    pub result: StreamResult,
}

/// One robot's life (module docs): check the service runs its plant's model, reset the
/// model first if `reset` (a robot with its own model, or the one robot that clears the
/// shared model), arrive at the gate with `ticket`, start `k · stagger` after the others'
/// common start, run its closed loop. It arrives at the gate whatever happens before, so the
/// others never wait for it in vain.
pub fn robot<R: Remote>(
    client: &mut R,
    k: usize,
    cfg: &StreamConfig,
    stagger: Duration,
    reset: bool,
    ticket: Ticket<'_>,
    progress: &(dyn Fn() + Sync),
) -> Result<RobotRun> {
    let ready = (|| -> Result<String> {
        crate::stream::check_dims(client, cfg.plant)?;
        if reset {
            client.reset().context("resetting the model")?;
        }
        let s = client.stats().context("reading the service's stats")?;
        Ok(lsogp_client::wire::WaitMode::from_wire(s.wait_mode)
            .map_or_else(|| "unknown".to_string(), |w| w.name().to_string()))
    })();
    let Some(start) = ticket.arrive(ready.is_ok()) else {
        ready?;
        bail!("robot {k} did not start: another robot of the fleet failed to get ready");
    };
    let service_wait = ready?;
    let at = start + stagger.saturating_mul(k as u32);
    while Instant::now() < at && !client.stop_requested() {
        std::thread::sleep(
            at.saturating_duration_since(Instant::now())
                .min(Duration::from_millis(10)),
        );
    }
    let started_after = start.elapsed();
    let result =
        closed_loop(client, cfg, &mut |_| progress()).with_context(|| format!("robot {k}"))?;
    Ok(RobotRun {
        robot: k,
        cfg: *cfg,
        started_after,
        service_wait,
        result,
    })
}

/// The median of `v` (the mean of the middle two for an even count; `None` when empty).
pub fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_are_distinct_per_run_and_robot_and_goals_follow_them() {
        let cfg = FleetConfig {
            plant: Plant::Mecanum,
            robots: 4,
            rate_hz: 100.0,
            seed: 7,
            stagger: Duration::from_secs(1),
            max_iterations: 250,
            timeout: Duration::from_millis(10),
            spin: Duration::from_micros(100),
        };
        let mut seen = std::collections::HashSet::new();
        for run in 0..3 {
            for k in 0..4 {
                let c = cfg.robot(run, k);
                assert!(seen.insert(c.seed), "seed {} twice", c.seed);
                let g = c.goal.unwrap_or_default();
                assert!((g.truncate().length() - 10.0).abs() < 1e-9, "goal {g}");
                assert_eq!(c.goal, Some(goal_for(Plant::Mecanum, c.seed)));
            }
        }
        assert_ne!(cfg.robot(0, 0).goal, cfg.robot(0, 1).goal);
        // The arm's goal is the in-process task's for the seed.
        assert_eq!(goal_for(Plant::Arm, 3), Plant::Arm.task(3, None).goal());
    }

    #[test]
    #[allow(clippy::panic)]
    fn the_gate_starts_all_or_none() {
        // No failure; robot 2 gives its ticket up; robot 1 panics holding it.
        for fail in [None, Some((2usize, false)), Some((1, true))] {
            let gate = Gate::new(4);
            let starts: Vec<Option<Instant>> = std::thread::scope(|s| {
                let hs: Vec<_> = (0..4)
                    .map(|k| {
                        let ticket = gate.ticket();
                        s.spawn(move || match fail {
                            Some((f, true)) if f == k => panic!("robot {k} fails"),
                            Some((f, false)) if f == k => {
                                drop(ticket);
                                None
                            }
                            _ => ticket.arrive(true),
                        })
                    })
                    .collect();
                hs.into_iter().map(|h| h.join().unwrap_or(None)).collect()
            });
            match fail {
                None => {
                    assert!(starts.iter().all(|s| s.is_some() && *s == starts[0]));
                }
                Some(_) => assert!(starts.iter().all(Option::is_none), "{fail:?}"),
            }
        }
    }

    #[test]
    fn a_robot_that_is_not_ready_releases_the_others_even_if_one_never_comes() {
        // Four robots, only three tickets ever handed out, one of them dropped: the two that
        // wait are released with `None`.
        let gate = Gate::new(4);
        let starts: Vec<Option<Instant>> = std::thread::scope(|s| {
            let waiting: Vec<_> = (0..2)
                .map(|_| {
                    let t = gate.ticket();
                    s.spawn(move || t.arrive(true))
                })
                .collect();
            drop(gate.ticket());
            waiting
                .into_iter()
                .map(|h| h.join().unwrap_or(Some(Instant::now())))
                .collect()
        });
        assert_eq!(starts, vec![None, None]);
    }

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&mut []), None);
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), Some(2.5));
    }
}
