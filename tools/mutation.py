"""Mutation testing of torchmi's core modules with mutmut (not part of the default CI run).

Run from the repository root::

    nice -n 19 python tools/mutation.py                      # every module, 40 mutants each
    nice -n 19 python tools/mutation.py --module io --sample 0   # io.py, every mutant

For each module the tracked files are copied to a scratch directory (the working tree is never
touched), mutmut (``pip install mutmut``, tested with 3.10) generates every mutant of the
module's files, a seeded random sample of them is run against the module's own fast test files,
and the killed / surviving counts are printed with the surviving mutants' names (inspect one with
``mutmut show NAME`` in the scratch directory, which ``--keep`` leaves in place).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: module -> (files mutated, test files run against them)
MODULES = {
    "dmp": (["torchmi/dmp/dmp.py", "torchmi/dmp/_primitive.py", "torchmi/dmp/_response.py",
             "torchmi/dmp/basis.py", "torchmi/dmp/phase.py"], ["tests/test_dmp.py"]),
    "moe": (["torchmi/moe/mixture.py", "torchmi/moe/_gaussian.py", "torchmi/moe/init.py"],
            ["tests/test_moe.py"]),
    "momp": (["torchmi/momp/mixture.py", "torchmi/momp/power.py"], ["tests/test_momp.py"]),
    "robot": (["torchmi/robot/*.py"], ["tests/test_robot.py"]),
    "io": (["torchmi/io.py"], ["tests/test_io.py"]),
}
#: mutmut's result names that count as killed
KILLED = {"killed", "timeout", "segfault", "suspicious"}


def toml_list(items: list[str]) -> str:
    return "[" + ", ".join(json.dumps(i) for i in items) + "]"


def mutmut(args: list[str], cwd: Path, log) -> None:
    subprocess.run([sys.executable, "-m", "mutmut", *args], cwd=cwd, stdout=log,
                   stderr=subprocess.STDOUT, check=False)


def run_module(name: str, sample: int, seed: int, keep: bool) -> dict:
    files, tests = MODULES[name]
    work = Path(tempfile.mkdtemp(prefix=f"torchmi-mutation-{name}-"))
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    for rel in tracked:
        if (ROOT / rel).is_file():
            (work / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, work / rel)
    with open(work / "pyproject.toml", "a") as fh:
        fh.write(f"\n[tool.mutmut]\nsource_paths = [\"torchmi\"]\n"
                 f"only_mutate = {toml_list(files)}\n"
                 f"pytest_add_cli_args_test_selection = {toml_list(tests)}\n"
                 "pytest_add_cli_args = [\"-q\", \"-x\", \"-p\", \"no:cacheprovider\"]\n")
    log = open(work / "mutation.log", "w")
    # generate every mutant and map tests to functions, without running any mutant yet
    mutmut(["run", "no-such-mutant"], work, log)
    names = sorted(key for meta in (work / "mutants").rglob("*.meta")
                   for key in json.loads(meta.read_text())["exit_code_by_key"])
    chosen = names if sample <= 0 or sample >= len(names) else sorted(
        random.Random(seed).sample(names, sample))
    mutmut(["run", *chosen], work, log)
    results = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"],
                             cwd=work, capture_output=True, text=True, check=False).stdout
    status = {}
    for line in results.splitlines():
        key, _, state = line.strip().rpartition(": ")
        if key in chosen:
            status[key] = state
    survived = sorted(k for k, s in status.items() if s not in KILLED)
    out = {"module": name, "mutants": len(names), "run": len(chosen),
           "killed": sum(s in KILLED for s in status.values()), "survived": survived,
           "states": {s: sum(v == s for v in status.values()) for s in set(status.values())},
           "workdir": str(work)}
    log.close()
    if not keep:
        shutil.rmtree(work, ignore_errors=True)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--module", choices=sorted(MODULES), action="append",
                        help="module(s) to mutate (default: all)")
    parser.add_argument("--sample", type=int, default=40,
                        help="random mutants per module (0: all of them)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", action="store_true", help="keep the scratch directories")
    args = parser.parse_args()
    total_run = total_killed = 0
    for name in args.module or list(MODULES):
        r = run_module(name, args.sample, args.seed, args.keep)
        total_run += r["run"]
        total_killed += r["killed"]
        print(f"{name}: {r['mutants']} mutants, {r['run']} run, {r['killed']} killed, "
              f"{len(r['survived'])} survived  {r['states']}", flush=True)
        for key in r["survived"]:
            print(f"    survived: {key}")
        if args.keep:
            print(f"    scratch: {r['workdir']}")
    print(f"total: {total_run} run, {total_killed} killed, {total_run - total_killed} survived")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
