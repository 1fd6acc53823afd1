"""MuJoCo as the simulator, lsogp as its model-learning backend: the paper's reaching loop.

A 7-joint arm (arm.xml) starts with no model. Every iteration it observes its end effector,
streams the sample (commanded joint angles -> observed position) to a running lsogp-service,
asks for the Jacobian once that sample is learned, takes a damped-least-squares step towards
the goal (Eqs. 21-22 of the paper) and moves its joints (position servos, 0.1 s of physics).

    cargo run --release -p lsogp-service -- --name mujoco --preset arm &
    pip install ./client/python -r examples/mujoco_reach/requirements.txt
    python examples/mujoco_reach/reach.py --service mujoco --goals 5

Prints success and iterations per goal and writes reach.png (distance per iteration).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import mujoco
import numpy as np

import lsogp_client

HERE = Path(__file__).resolve().parent


class Arm:
    """The MuJoCo model and data, commanded by joint angles."""

    def __init__(self):
        self.model = mujoco.MjModel.from_xml_path(str(HERE / "arm.xml"))
        self.data = mujoco.MjData(self.model)
        self.ee = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "ee")
        self.substeps = int(round(0.1 / self.model.opt.timestep))
        mujoco.mj_forward(self.model, self.data)

    def move(self, q_cmd: np.ndarray) -> None:
        """Command the joints and simulate 0.1 s."""
        self.data.ctrl[:] = q_cmd
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)

    def position(self) -> np.ndarray:
        """The end effector's position."""
        return self.data.site_xpos[self.ee].copy()

    def reachable_goal(self, rng: np.random.Generator, start: np.ndarray) -> np.ndarray:
        """A random reachable point at least 0.3 m from `start` (forward kinematics of a random
        joint vector on a scratch copy of the data)."""
        scratch = mujoco.MjData(self.model)
        while True:
            scratch.qpos[:] = rng.uniform(-1.0, 1.0, self.model.nq)
            mujoco.mj_kinematics(self.model, scratch)
            g = scratch.site_xpos[self.ee].copy()
            if np.linalg.norm(g - start) >= 0.3:
                return g


def dls_step(jac: np.ndarray, dy: np.ndarray, w: float) -> np.ndarray:
    """Damped least squares, Eq. 22: dx = J^T (J J^T + w^2 I)^-1 dy."""
    return jac.T @ np.linalg.solve(jac @ jac.T + w * w * np.eye(jac.shape[0]), dy)


def _run(
    args: argparse.Namespace, rng: np.random.Generator, arm: Arm, client: lsogp_client.Client
) -> tuple[list[dict], list[float]]:
    """The reaching loop over the goals: per-goal records and the distance per iteration."""
    if (client.input_dim, client.output_dim) != (arm.model.nu, 3):
        raise lsogp_client.LsogpDimensionError(
            f"the service runs a model with d_x = {client.input_dim}, d_y = {client.output_dim}; "
            f"this arm needs d_x = {arm.model.nu}, d_y = 3 (start it with --preset arm)"
        )
    q = np.zeros(arm.model.nu)
    arm.move(q)
    results, distances = [], []
    for g in range(args.goals):
        goal = arm.reachable_goal(rng, arm.position())
        reached, it = False, 0
        for it in range(1, args.max_iterations + 1):
            y = arm.position() + rng.normal(0.0, args.noise, 3)
            dist = float(np.linalg.norm(goal - arm.position()))
            distances.append(dist)
            if dist < args.tolerance:
                reached = True
                break
            seq = client.learn(q, y)
            jac = client.jacobian(q, min_learned_seq=seq)
            step = dls_step(jac, goal - y, args.damping)
            explore = args.explore * min(dist, 1.0)
            q = q + args.rho * step + rng.normal(0.0, explore, q.shape)
            arm.move(q)
        results.append({"goal": g, "reached": reached, "iterations": it,
                        "distance": float(np.linalg.norm(goal - arm.position()))})
        print(f"goal {g}: {'reached' if reached else 'NOT reached'} in {it} iterations "
              f"(distance {results[-1]['distance']:.4f} m)", flush=True)
    stats = client.stats()
    print(f"the service learned {stats['learned']} samples in {stats['leaves']} local models")
    return results, distances


def reach(args: argparse.Namespace) -> list[dict]:
    """Run the loop over the goals; returns one record per goal."""
    rng = np.random.default_rng(args.seed)
    arm = Arm()
    with lsogp_client.Client(
        args.service, timeout=args.timeout, connect_timeout=args.connect_timeout
    ) as client:
        results, distances = _run(args, rng, arm, client)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        ax.semilogy(distances)
        ax.axhline(args.tolerance, color="k", lw=0.8, ls="--")
        ax.set_xlabel("iteration (all goals)")
        ax.set_ylabel("distance to goal [m]")
        ax.set_title("MuJoCo arm reaching with the lsogp learner service")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=100)
        print(f"plot written to {args.plot}")
    return results


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line arguments."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--service", default="mujoco", help="the learner service's --name")
    p.add_argument("--goals", type=int, default=5)
    p.add_argument("--max-iterations", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tolerance", type=float, default=0.02, help="m")
    p.add_argument("--noise", type=float, default=0.01, help="observation noise, m")
    p.add_argument("--damping", type=float, default=0.05, help="w of Eq. 21")
    p.add_argument("--rho", type=float, default=0.1, help="step size")
    p.add_argument("--explore", type=float, default=0.1, help="rad per m of distance")
    p.add_argument("--timeout", type=float, default=2.0, help="per call, s")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="waiting for the service, s")
    p.add_argument("--plot", default="reach.png", help="PNG to write ('' for none)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point: exit code 0 if every goal was reached."""
    args = parse(argv)
    try:
        results = reach(args)
    except lsogp_client.LsogpError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0 if all(r["reached"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
