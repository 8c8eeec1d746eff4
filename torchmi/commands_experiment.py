"""``torchmi experiment``: the measured results of the catching and mental-training issues.

* ``torchmi experiment catching``: catch success of the MoMP, untrained and after 100 physical
  PoWER trials, with imagined pre-selection off and on, in the open and in the obstacle scene.
* ``torchmi experiment ratio``: held-out catch success against physical throws for imagined
  shares 0-95% (writes ``ratio.csv``; ``torchmi plot ratio --csv ratio.csv`` draws it).
* ``torchmi experiment body``: what the arm's dynamics change (lag of fast catches, slow
  tracking), the learned self-model (prediction, parameter recovery), torch vs MuJoCo.
* ``torchmi experiment misspecified``: heavy imagery in a wrong world (or body) model,
  validation off/on.
* ``torchmi experiment perception``: catch-point error and untrained catch success across a
  family of physics (drag, per-throw spin, capture noise) for the regression, the gray-box world
  model fitted on 10 and 40 flights and the true model; spin recovery.
  ``torchmi experiment catching --perception world_model``: the catching table perceiving through
  a gray box fitted on 40 physical flights.
* ``torchmi experiment transfer``: physical throws the iiwa needs from the planar arm's learned
  skill vs from its own untrained MoMP, with and without imagery, and the reverse (issue 20;
  ``--world mujoco`` for the iiwa in MuJoCo; writes ``transfer.json`` (``transfer_forward.json``
  / ``transfer_reverse.json`` for one direction) and the skill database ``skills/``).

Every experiment runs with the arm's body (``tm.ArmDynamics``) in torchmi's world by default;
``--world mujoco`` runs it in MuJoCo (ball and arm), ``--kinematic`` in the seed's setting (pure
kinematics, torchmi's world).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from .cli import subcommand


def _noise(text: str) -> float | None:
    """``--imagined-noise``: metres, or ``estimate`` (None)."""
    if text == "estimate":
        return None
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected metres or 'estimate', got {text!r}") from exc
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a noise >= 0, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchmi experiment", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("which", choices=("catching", "ratio", "misspecified", "perception", "body",
                                     "transfer"))
    p.add_argument("--seeds", type=int, default=None,
                   help="number of seeds, run as seeds --first-seed, +1, ... (default: 3; "
                        "'perception': 2)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="the first seed (default 0), so that further seeds can run as separate "
                        "processes")
    p.add_argument("--perception", choices=("regression", "world_model"), default="regression",
                   help="'catching': how the robot predicts the catch point (default: "
                        "regression, the seed's setting)")
    p.add_argument("--n-eval", type=int, default=None,
                   help="held-out physical throws the success is measured on (default: 1000 "
                        "for 'catching', 400 for 'perception', 300 for 'ratio' and "
                        "'misspecified')")
    p.add_argument("--shares", type=float, nargs="+", default=[0.0, 0.5, 0.75, 0.9, 0.95],
                   help="'ratio': shares of imagined practice, each in [0, 1) (default: "
                        "0 0.5 0.75 0.9 0.95, i.e. physical only up to 95%% imagined)")
    p.add_argument("--max-budget", type=int, default=40,
                   help="'ratio', 'misspecified': physical throws per run, in cycles of --eta "
                        "(default: 40; the README's table uses 80)")
    p.add_argument("--eta", type=int, default=10,
                   help="physical throws per mental-training cycle (default: 10)")
    p.add_argument("--out", type=Path, default=Path("experiments"),
                   help="folder the CSV is written to, created if missing (default: "
                        "./experiments/, git-ignored)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--world", choices=("torch", "mujoco"), default="torch",
                   help="physical world: torchmi's simulator or MuJoCo (the mujoco extra)")
    p.add_argument("--kinematic", action="store_true",
                   help="the seed's setting: no body, the hand follows the plan exactly")
    p.add_argument("--models", nargs="+", default=None,
                   choices=("learned", "no-drag", "drag-x3", "wrong-body"),
                   help="'misspecified': which models in the robot's head (default: all)")
    p.add_argument("--adapt", nargs="+", choices=("off", "on"), default=["off", "on"],
                   help="'misspecified': the validation's ratio adaptation off and/or on "
                        "(default: both)")
    p.add_argument("--imagined-noise", default="0", type=_noise,
                   help="'ratio': capture noise of imagined observations in metres, or "
                        "'estimate' (from the world model's fit residual); default 0")
    p.add_argument("--chi", type=int, default=30,
                   help="'transfer': imagined throws per cycle with imagery (default 30)")
    p.add_argument("--cycles", type=int, default=4,
                   help="'transfer': cycles of --eta physical throws per run (default 4)")
    p.add_argument("--level", type=float, default=0.7,
                   help="'transfer': held-out success level of the iiwa (default 0.7)")
    p.add_argument("--reverse-level", type=float, default=0.6,
                   help="'transfer': held-out success level of the planar arm (default 0.6)")
    p.add_argument("--starts", nargs="+", choices=("scratch", "transfer", "transfer+wm"),
                   default=["scratch", "transfer"],
                   help="'transfer': the target's starts: its own untrained MoMP, the "
                        "transferred skill, and that perceiving through the source's world model")
    p.add_argument("--directions", nargs="+", choices=("forward", "reverse"),
                   default=["forward", "reverse"],
                   help="'transfer': planar -> iiwa (forward) and/or iiwa -> planar (reverse; "
                        "alone it reads the iiwa skills a forward run stored under --out)")
    return p


def _progress(line: str) -> None:
    """Progress goes to stderr, so that stdout holds only the results."""
    print(line, file=sys.stderr, flush=True)


@subcommand("experiment", "measured results: catching | ratio | misspecified | perception | body "
                          "| transfer")
def experiment(argv: list[str]) -> int:
    """Run one experiment, print its table and write its CSV under ``--out``."""
    from .training import experiments as ex

    args = _parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    n_seeds = args.seeds if args.seeds is not None else 2 if args.which == "perception" else 3
    seeds = tuple(range(args.first_seed, args.first_seed + n_seeds))
    _progress(f"torchmi experiment {args.which}: {len(seeds)} seed(s); progress below, the "
              f"table on stdout at the end")
    if args.kinematic and args.world == "mujoco":
        raise SystemExit("torchmi experiment: --kinematic needs --world torch (MuJoCo's arm "
                         "always has a body)")
    setting = {"world": args.world, "body": not args.kinematic}
    start = time.perf_counter()
    if args.which == "perception":
        _perception(ex, seeds, 400 if args.n_eval is None else args.n_eval, args.out)
    elif args.which == "transfer":
        _transfer(args, seeds)
    elif args.which == "catching":
        rows = ex.catching_table(n_eval=1000 if args.n_eval is None else args.n_eval, seeds=seeds,
                                 perception=args.perception, progress=_progress, **setting)
        print(f"perception: {args.perception}")
        print("| scene | pre-selection | goal variations | policy | catch success |\n"
              "|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['scene']} | {'on' if r['preselect'] else 'off'} | "
                  f"{r['goal_variations']} | {r['policy']} | "
                  f"{r['success']:.3f} ± {r['std']:.3f} |")
        ex.write_csv(rows, args.out / "catching.csv", ("scene", "preselect", "goal_variations",
                                                       "policy", "success", "std"))
    elif args.which == "body":
        import json

        result = ex.body_experiment(n=1000 if args.n_eval is None else args.n_eval)
        text = json.dumps(result, indent=1)
        print(text)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "body.json").write_text(text)
    elif args.which == "ratio":
        noise = args.imagined_noise
        rows = ex.ratio_experiment(shares=args.shares, max_budget=args.max_budget, eta=args.eta,
                                   seeds=seeds, n_eval=300 if args.n_eval is None else args.n_eval,
                                   imagined_noise=noise, progress=_progress, **setting)
        summary = ex.summarise(rows)
        print(ex.format_table(summary))
        base = [s for s in summary if s["imagery_share"] == 0.0]
        if base:
            top = max(base, key=lambda s: s["physical_budget"])
            for share in sorted({s["imagery_share"] for s in summary} - {0.0}):
                need = ex.budget_to_match(summary, share, top["mean"])
                print(f"share {share:.0%}: reaches physical-only success at "
                      f"{top['physical_budget']} throws ({top['mean']:.3f}) with "
                      f"{need if need is not None else 'more than ' + str(args.max_budget)} "
                      "physical throws")
        ex.write_csv(rows, args.out / "ratio.csv")
    else:
        n_eval = 300 if args.n_eval is None else args.n_eval
        rows = ex.misspecified_experiment(seeds=seeds, n_eval=n_eval,
                                          max_budget=args.max_budget, eta=args.eta,
                                          progress=_progress, models=args.models,
                                          adapt=[a == "on" for a in args.adapt], **setting)
        print("| world model | validation adapts ratio | seed | success | divergence "
              "detected in cycles | imagined throws |\n|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['model']} | {r['adapt_ratio']} | {r['seed']} | {r['success']:.3f} | "
                  f"{r['detected']} | {r['imagined_throws']} |")
        ex.write_csv(rows, args.out / "misspecified.csv", ("model", "adapt_ratio", "seed",
                                                           "success", "detected",
                                                           "imagined_throws"))
    print(f"({time.perf_counter() - start:.0f} s; CSV in {args.out}/)")
    return 0


def _transfer(args, seeds) -> None:
    """Print the transfer table (issue 20); write the rows as JSON and the skills under --out."""
    import json

    from .training import transfer as tr

    rows = tr.transfer_experiment(seeds=seeds, eta=args.eta, chi=args.chi, cycles=args.cycles,
                                  source_cycles=args.cycles,
                                  n_eval=100 if args.n_eval is None else args.n_eval,
                                  level=args.level, reverse_level=args.reverse_level,
                                  world=args.world, directions=args.directions,
                                  starts=args.starts,
                                  database=args.out / "skills", progress=_progress)
    budgets = " / ".join(str(i * args.eta) for i in range(args.cycles + 1))
    print(f"held-out success (mean ± sd over seeds {list(seeds)}) after {budgets} physical "
          f"throws; imagery: {args.chi} imagined throws per {args.eta} physical\n")
    print("| direction | start | imagery | success after " + budgets + " | throws to level "
          "(per seed) |\n|---|---|---|---|---|")
    for s in tr.summarise_transfer(rows):
        curve = " / ".join(f"{m:.2f}±{d:.2f}" for m, d in zip(s["mean"], s["sd"],
                                                                       strict=True))
        throws = ", ".join("-" if t is None else str(t) for t in s["throws"])
        print(f"| {s['direction']} | {s['start']} | {'on' if s['imagery'] else 'off'} | "
              f"{curve} | {s['level']}: {throws} |")
    args.out.mkdir(parents=True, exist_ok=True)
    name = "transfer.json" if len(args.directions) == 2 else f"transfer_{args.directions[0]}.json"
    (args.out / name).write_text(json.dumps(rows, indent=1))


def _perception(ex, seeds, n_eval: int, out: Path) -> None:
    """Print the perception tables (issue 12) and write ``perception.csv``."""
    rows = ex.perception_table(seeds=seeds, n_eval=n_eval, progress=_progress)
    summary = ex.summarise_perception(rows)
    cols = ["regression", "regression, known g", "graybox@10", "graybox@40", "true model"]

    def key(s):
        return s["predictor"] if s["predictor"] != "graybox" else f"graybox@{s['flights']}"

    def rng(stat, scale, fmt):
        lo, hi, mean = stat
        return f"{mean * scale:{fmt}} ({lo * scale:{fmt}}-{hi * scale:{fmt}})"
    physics = sorted({(s["drag"], s["spin_std"], s["noise_std"]) for s in summary},
                     key=lambda x: (x[1], x[0]))
    cell = {(s["drag"], s["spin_std"], s["noise_std"], key(s)): s for s in summary}
    print(f"median catch-point error from 0.25 s of flight (cm) / untrained MoMP success "
          f"(open scene, pre-selection on); mean (range) over seeds {list(seeds)}, "
          f"{n_eval} throws each\n")
    print("| drag (1/m) | spin std (1/s) | Magnus p90 (m/s^2) | noise (mm) | "
          + " | ".join(cols) + " |")
    print("|---|---|---|---|" + "---|" * len(cols))
    for d, sp, nz in physics:
        cells = []
        for c in cols:
            s = cell.get((d, sp, nz, c))
            cells.append("" if s is None else f"{rng(s['median_error'], 100, '.1f')} / "
                         f"{rng(s['success'], 1, '.2f')}")
        p90 = cell[(d, sp, nz, "true model")]["magnus_p90"]
        print(f"| {d} | {sp} | {p90:.1f} | {nz * 1000:.0f} | " + " | ".join(cells) + " |")
    print("\nspin recovery: median end-point error from 30 % of the flight (cm), fitted gray box "
          "vs true model, and corr(estimated, true Magnus vector)\n")
    print("| drag | spin std | noise (mm) | graybox@40 | true model | ratio | corr graybox@40 "
          "| corr true model |\n|---|---|---|---|---|---|---|---|")
    for d, sp, nz in physics:
        g, t = cell[(d, sp, nz, "graybox@40")], cell[(d, sp, nz, "true model")]
        ratio = g["end_error_30"][2] / t["end_error_30"][2]
        print(f"| {d} | {sp} | {nz * 1000:.0f} | {rng(g['end_error_30'], 100, '.2f')} | "
              f"{rng(t['end_error_30'], 100, '.2f')} | {ratio:.2f} | "
              f"{rng(g['spin_corr'], 1, '.3f')} | {rng(t['spin_corr'], 1, '.3f')} |")
    ex.write_csv(rows, out / "perception.csv", ex.PERCEPTION_COLUMNS)
