"""Control of the iiwa -> planar transfer: is the jump-start the iiwa's primitive family or what
it learned? Held-out planar success at 0 physical throws from the iiwa's projected MoMP, untrained
(:func:`torchmi.serial_catching_momp`, as the experiment builds it) and trained (the skills a
``torchmi experiment transfer`` run stored), and from the planar arm's own untrained MoMP; the
same held-out throws as the experiment (``eval_seed = 10000 + seed``). Needs MuJoCo.

Run: ``python benchmarks/exp_transfer_control.py experiments/skills [--seeds 0 1 2]``.
"""

from __future__ import annotations

import argparse

import torch

import torchmi as tm
from torchmi.training.experiments import catching_setting


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("database", help="the skills/ folder of a 'torchmi experiment transfer' run")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--n-eval", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(1)
    db = tm.SkillDatabase(args.database)
    for seed in args.seeds:
        world = tm.SerialMujocoWorld(dtype=torch.float64)
        iiwa = tm.SerialCatchingTask(world.arm, world, body=tm.SerialDynamics.iiwa(world.arm))
        g = torch.Generator().manual_seed(seed)
        untrained = tm.serial_catching_momp(iiwa, world.throw(10, generator=g))
        starts = {"iiwa untrained, projected": tm.Skill.from_task(iiwa, untrained),
                  "iiwa trained, projected": db.load(f"iiwa-seed{seed}"), "planar own": None}
        out = {}
        for name, skill in starts.items():
            planar = catching_setting("torch", body=True)
            momp = (tm.catching_momp().double() if skill is None
                    else tm.transfer_skill(skill, planar).policy(planar))
            run = tm.MentalTraining(planar, momp, n_eval=args.n_eval, eval_seed=10_000 + seed)
            out[name] = round(run.evaluate(), 2)
        print(f"seed {seed}: held-out planar success at 0 throws {out}", flush=True)


if __name__ == "__main__":
    main()
