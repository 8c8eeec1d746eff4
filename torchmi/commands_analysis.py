"""``torchmi compare`` and ``torchmi plot``: comparisons of training methods and the seed's figures.

Both run single-threaded by default (``--threads``): their problems are small, and on a busy
machine torch's thread pool costs far more than it gains.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path

import torch
import yaml

from .cli import CONFIGS, config_path, subcommand

#: the comparison configs (a folder of their own: ``configs/*.yaml`` are Lightning runs)
COMPARE_CONFIGS = CONFIGS / "compare"


@contextlib.contextmanager
def _threads(n: int) -> Iterator[None]:
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def compare_config(name: str) -> Path:
    """A shipped comparison config by name (``"compare_moe"``) or a path to any YAML file."""
    return config_path(name, COMPARE_CONFIGS, "torchmi compare")


def _show(path: Path) -> None:
    from .plotting import pyplot

    plt = pyplot()
    if plt.get_backend().lower() == "agg":
        return
    img = plt.imread(path)
    plt.figure(figsize=(img.shape[1] / 100, img.shape[0] / 100))
    plt.imshow(img)
    plt.axis("off")
    plt.show()


@subcommand("compare", "EM / closed form vs gradient descent (configs/compare/*.yaml)")
def compare(argv: list[str]) -> int:
    """``torchmi compare --config NAME [--out DIR] [--seeds 0 1 2]``.

    Writes ``DIR/table.md`` (mean ± std over seeds), ``DIR/table.csv``, ``DIR/history.csv``
    (per-iteration histories, long format) and ``DIR/curves.png``; prints the table.
    """
    from .plotting import plot_comparison
    from .training.compare import run_comparison

    parser = argparse.ArgumentParser(prog="torchmi compare", description=compare.__doc__)
    parser.add_argument("--config", required=True,
                        help="shipped config name (compare_moe, compare_moe_multimodal, "
                             "compare_dmp, compare_world, compare_moe_tiny, compare_policy, "
                             "compare_policy_mujoco, compare_policy_tiny) or a YAML path")
    parser.add_argument("--out", default=None,
                        help="output folder (default: runs/compare/CONFIG_NAME)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="override the config's seeds")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--show", action="store_true", help="show the figure if a display exists")
    args = parser.parse_args(argv)
    path = compare_config(args.config)
    config = yaml.safe_load(path.read_text()) or {}
    if args.seeds is not None:
        config["seeds"] = args.seeds
    out = Path(args.out or Path("runs") / "compare" / path.stem)
    out.mkdir(parents=True, exist_ok=True)
    with _threads(args.threads):
        comp = run_comparison(config)
    table = comp.markdown()
    (out / "table.md").write_text(f"{comp.task}: {comp.title}\n\n{table}\n")
    rows = comp.table()
    with open(out / "table.csv", "w") as fh:
        keys = list(rows[0])
        fh.write(",".join(keys) + "\n")
        fh.writelines(",".join(str(r[k]) for k in keys) + "\n" for r in rows)
    comp.write_csv(out / "history.csv")
    png = plot_comparison(comp, out / "curves.png")
    print(f"{comp.task}: {comp.title}\n\n{table}\n")
    print(f"torchmi compare: wrote {out / 'table.md'}, {out / 'table.csv'}, "
          f"{out / 'history.csv'}, {png}")
    if args.show:
        _show(png)
    return 0


#: where ``torchmi plot ratio`` looks for its CSV when ``--csv`` is not given, in order
RATIO_CSVS = (Path("experiments") / "ratio.csv", Path("docs") / "results" / "ratio.csv")


@subcommand("plot", "the seed's figures as PNGs (torchmi plot TARGET|all)")
def plot(argv: list[str]) -> int:
    """``torchmi plot TARGET [--out PATH] [--csv RATIO_CSV] [--show]``; ``all`` makes every
    target into ``--out`` (a folder). ``ratio`` draws the CSV of ``torchmi experiment ratio``:
    ``--csv``, else the first of ``experiments/ratio.csv`` (where the experiment writes) and
    ``docs/results/ratio.csv`` (the README's) that exists; ``all`` says so when there is none."""
    from .plotting import TARGETS

    targets = "\n".join(f"  {name:<16} {help}" for name, (_, help) in TARGETS.items())
    parser = argparse.ArgumentParser(prog="torchmi plot", description=plot.__doc__,
                                     epilog="targets:\n" + targets,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("target", choices=[*TARGETS, "all"])
    parser.add_argument("--out", default=None,
                        help="PNG path (default figures/TARGET.png); a folder for 'all'")
    parser.add_argument("--csv", default=None,
                        help="ratio: the CSV of `torchmi experiment ratio` (imagery_share, "
                             "physical_budget, seed, success); default: experiments/ratio.csv "
                             "or docs/results/ratio.csv, the first that exists")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--show", action="store_true", help="show the figure if a display exists")
    args = parser.parse_args(argv)
    if args.csv is None:
        args.csv = next((p for p in RATIO_CSVS if p.is_file()), None)
    if args.target == "ratio" and args.csv is None:
        parser.error("ratio: --csv PATH is required (no experiments/ratio.csv or "
                     "docs/results/ratio.csv here; run `torchmi experiment ratio` first)")
    if args.target == "all":
        folder = Path(args.out or "figures")
        jobs = [(name, folder / f"{name}.png") for name in TARGETS
                if name != "ratio" or args.csv is not None]
        if args.csv is None:
            print("torchmi plot all: skipped ratio: it draws the CSV of `torchmi experiment "
                  "ratio`, and there is no experiments/ratio.csv or docs/results/ratio.csv "
                  "here (pass --csv PATH)", file=sys.stderr)
    else:
        out = Path(args.out or "figures")
        # an existing folder (or a path without a suffix) gets TARGET.png inside it
        if out.is_dir() or not out.suffix:
            out = out / f"{args.target}.png"
        jobs = [(args.target, out)]
    with _threads(args.threads):
        for name, out in jobs:
            fn = TARGETS[name][0]
            png = fn(out, args.csv) if name == "ratio" else fn(out)
            print(f"torchmi plot: wrote {png}", file=sys.stdout)
            if args.show:
                _show(png)
    return 0
