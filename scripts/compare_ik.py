"""Waypoint IK: sim.kinematics.inverse_kinematics against pytorch-kinematics' own solvers.

On the executor's waypoints (the recorded ``arm_pose`` trajectories of test datasets, as
``sim.executor.execute`` receives a motion), every solver starts from the rest posture
``ARM_HOME`` and must respect the joint limits. Per solver: the share of waypoints reached
within 1 mm / 0.01 rad (checked by FK), wall time per trajectory, and path continuity (the
largest joint step between consecutive waypoints, and the steps above 0.2 rad: a jump of the arm
to another IK branch).

- ours:    damped least squares on the pk Jacobian, warm-started waypoint by waypoint, every
           iterate clamped to the limits (``inverse_kinematics(..., on_miss="nearest")``);
- pk-seq:  ``pk.PseudoInverseIK`` waypoint by waypoint, warm-started from the previous solution
           (one retry) -- the same scheme on pk's solver;
- pk-batch-N: ``pk.PseudoInverseIK`` on all waypoints at once (pk's batched use), N retries
           per waypoint (the rest posture and N-1 uniform in the limits); per waypoint the
           converged retry nearest the previous waypoint's choice;
- pk-LM-seq: as pk-seq with ``lm_damping=0.1`` and pk's backtracking line search;
- ours-back, pk-seq-back: the executor's scheme (``sim.executor.execute``): the grasp (the last
           pose) solved first, nearest the rest posture among 25 starts, then the path tracked
           backwards from it, with our solver / pk's.

    python scripts/compare_ik.py DATASET_DIR [DATASET_DIR ...] [--limit 10]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from sim.kinematics import forward_kinematics, inverse_kinematics, joint_limits, panda_chain
from sim.robot import ARM_HOME
from tacpromp_torch.data import load_dataset
from tacpromp_torch.orientation import geodesic_angle, quaternion_to_matrix

TOL = (1e-3, 1e-2)


def _errors(q: torch.Tensor, poses: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    got = forward_kinematics(q, continuous=False)
    return ((got[:, :3] - poses[:, :3]).norm(dim=-1).numpy(),
            geodesic_angle(got[:, 3:], poses[:, 3:]).numpy())


def ours(poses: torch.Tensor, q0=None) -> torch.Tensor:
    q0 = torch.as_tensor(ARM_HOME) if q0 is None else q0
    return inverse_kinematics(poses, q0, on_miss="nearest")


def _backward(solver):
    """The executor's scheme: the grasp (last pose) solved first, nearest the rest posture
    among 25 starts, then the path tracked backwards from it."""
    def run(poses: torch.Tensor) -> torch.Tensor:
        home = torch.as_tensor(ARM_HOME)
        qT = inverse_kinematics(poses[-1:], home, restarts=24, seed=0, restart_scale=0.6,
                                prefer=home, on_miss="nearest")[0]
        return solver(poses.flip(0), qT).flip(0)
    return run


def _targets(poses: torch.Tensor):
    import pytorch_kinematics as pk
    m = torch.eye(4, dtype=poses.dtype).repeat(len(poses), 1, 1)
    m[:, :3, :3] = quaternion_to_matrix(poses[:, 3:])
    m[:, :3, 3] = poses[:, :3]
    return pk.Transform3d(matrix=m, dtype=poses.dtype)


def _pk_solver(retry_configs: torch.Tensor, **kw):
    import pytorch_kinematics as pk
    chain = panda_chain()
    return pk.PseudoInverseIK(chain, retry_configs=retry_configs, joint_limits=joint_limits(),
                              pos_tolerance=TOL[0], rot_tolerance=TOL[1],
                              early_stopping_any_converged=True, **kw)


def _pick(sol, prev: torch.Tensor) -> torch.Tensor:
    """(7,) the converged retry nearest ``prev``, else the one of least error."""
    q = sol.solutions[0]
    ok = sol.converged[0]
    if bool(ok.any()):
        d = torch.where(ok, (q - prev).norm(dim=-1), torch.full_like(ok, 1e9, dtype=q.dtype))
        return q[int(d.argmin())]
    return q[int((sol.err_pos[0] + 0.1 * sol.err_rot[0]).argmin())]


def pk_sequential(poses: torch.Tensor, q0=None, **kw) -> torch.Tensor:
    q = torch.as_tensor(ARM_HOME if q0 is None else q0, dtype=poses.dtype)
    out = []
    targets = _targets(poses)
    for t in range(len(poses)):
        it = {"max_iterations": 100 if t == 0 else 30, **kw}
        sol = _pk_solver(q[None].clone(), **it).solve(targets[t])
        q = _pick(sol, q)
        out.append(q)
    return torch.stack(out)


def pk_batch(poses: torch.Tensor, retries: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    lim = joint_limits()
    starts = [torch.as_tensor(ARM_HOME)[None]]
    if retries > 1:
        starts.append(lim[:, 0] + torch.rand(retries - 1, 7, generator=g, dtype=torch.float64)
                      * (lim[:, 1] - lim[:, 0]))
    sol = _pk_solver(torch.cat(starts), max_iterations=100).solve(_targets(poses))
    q_all, ok = sol.solutions, sol.converged
    err = sol.err_pos + 0.1 * sol.err_rot
    prev = torch.as_tensor(ARM_HOME)
    out = []
    for t in range(len(poses)):
        if bool(ok[t].any()):
            d = torch.where(ok[t], (q_all[t] - prev).norm(dim=-1),
                            torch.full((len(ok[t]),), 1e9, dtype=torch.float64))
            prev = q_all[t, int(d.argmin())]
        else:
            prev = q_all[t, int(err[t].argmin())]
        out.append(prev)
    return torch.stack(out)


def pk_lm_sequential(poses: torch.Tensor, q0=None) -> torch.Tensor:
    import pytorch_kinematics as pk
    return pk_sequential(poses, q0, lm_damping=0.1, line_search=pk.BacktrackingLineSearch())


SOLVERS = {"ours": ours, "pk-seq": pk_sequential, "pk-LM-seq": pk_lm_sequential,
           "ours-back": _backward(ours), "pk-seq-back": _backward(pk_sequential),
           "pk-batch-1": lambda p: pk_batch(p, 1), "pk-batch-8": lambda p: pk_batch(p, 8)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--limit", type=int, default=10)
    ap.add_argument("--solvers", default="ours,pk-seq,ours-back,pk-seq-back,pk-batch-1,pk-batch-8")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    trajs = [torch.as_tensor(d.arrays["arm_pose"]) for path in args.datasets
             for d in load_dataset(path).demos[:args.limit]]
    lim = joint_limits()
    print(f"{len(trajs)} trajectories, {sum(len(t) for t in trajs)} waypoints")
    for name in args.solvers.split(","):
        ok = n = jumps = within = 0
        step_max, secs, worst = 0.0, [], (0.0, 0.0)
        for poses in trajs:
            t0 = time.perf_counter()
            q = SOLVERS[name](poses)
            secs.append(time.perf_counter() - t0)
            e_p, e_r = _errors(q, poses)
            ok += int(((e_p <= TOL[0]) & (e_r <= TOL[1])).sum())
            n += len(poses)
            steps = (q[1:] - q[:-1]).abs().max(dim=-1).values
            step_max = max(step_max, float(steps.max()))
            jumps += int((steps > 0.2).sum())
            within += int(((q >= lim[:, 0] - 1e-9) & (q <= lim[:, 1] + 1e-9)).all(dim=-1).sum())
            worst = (max(worst[0], float(e_p.max())), max(worst[1], float(e_r.max())))
        print(f"{name:11s} reached {ok}/{n} ({100 * ok / n:.1f} %) within 1 mm / 0.01 rad; "
              f"worst {worst[0] * 1000:.2f} mm / {worst[1]:.4f} rad; {np.mean(secs):.2f} s "
              f"per trajectory (median {np.median(secs):.2f}); largest joint step "
              f"{step_max:.3f} rad, steps > 0.2 rad: {jumps}; in limits {within}/{n}", flush=True)


if __name__ == "__main__":
    main()
