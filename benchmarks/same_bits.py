"""Does a change keep the trainer's arithmetic? The same configs trained by the code
at a git ref and by the working tree, their parquet files compared cell for cell.

    .venv/bin/python benchmarks/same_bits.py 9273b4a                  # smoke + quickstart
    .venv/bin/python benchmarks/same_bits.py main --configs smoke lunar-tiny

A refactor that claims "no change in arithmetic" must print IDENTICAL for every
config (on the same machine: XLA:CPU rounds per CPU kind). Each side runs in its own
process with its own source on PYTHONPATH; the ref is exported with `git archive`.
Configs: any file under configs/ by stem, plus "lunar-tiny" (3 LunarLander runs, 3,000
steps, the default backend). Exit code 1 when any table differs.

The diagnostics table has one row per run and chunk, so a change of where chunks end
changes it while the training stays the same: `--tables evaluations episodes` then
compares what does not depend on chunking. The final policies (`policies.npz`) are
always compared.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
TABLES = ("evaluations", "episodes", "diagnostics")
EXTRA = {
    "lunar-tiny": ["configs/lunar.yaml", "--set", "seeds=1", "total_steps=3000", "tau_sweep=[]", "eval_every_episodes=5",
                   "eval_episodes=3", "chunk_steps=1000", "learning_starts=500"],
}


def export(ref: str, into: Path) -> Path:
    """The tree at `ref`, extracted under `into`."""
    archive = into / "ref.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive), ref], check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(into / "src-ref", filter="data")
    return into / "src-ref"


def train(source: Path, config: str, out: Path) -> None:
    args = EXTRA.get(config, [f"configs/{config}.yaml"])
    env = {**os.environ, "PYTHONPATH": str(source / "src")}
    cmd = [sys.executable, "-m", "vbdsqn_jax.sweep", *args, "--out", str(out), "--force", "--no-progress", "--no-report"]
    subprocess.run(cmd, cwd=source, env=env, check=True, capture_output=True, text=True)


def differences(a: Path, b: Path, tables=TABLES) -> list[str]:
    """The (table, column) pairs whose cells differ, or whose shapes do, and the
    final policies' arrays that differ."""
    out = []
    with np.load(a / "policies.npz") as x, np.load(b / "policies.npz") as y:
        if sorted(x.files) != sorted(y.files):
            out.append("policies: arrays")
        else:
            out += [f"policies.{k}" for k in x.files if not np.array_equal(x[k], y[k])]
    for name in tables:
        x, y = pd.read_parquet(a / f"{name}.parquet"), pd.read_parquet(b / f"{name}.parquet")
        if list(x.columns) != list(y.columns) or len(x) != len(y):
            out.append(f"{name}: shape {x.shape} vs {y.shape}")
            continue
        for col in x.columns:
            if col == "eval_returns":
                same = all(np.array_equal(np.asarray(p), np.asarray(q)) for p, q in zip(x[col], y[col]))
            else:
                same = bool(((x[col] == y[col]) | (x[col].isna() & y[col].isna())).all())
            if not same:
                out.append(f"{name}.{col}")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("ref", help="the git ref to compare the working tree with")
    p.add_argument("--configs", nargs="+", default=["smoke", "quickstart"])
    p.add_argument("--tables", nargs="+", default=list(TABLES), choices=TABLES, help="the tables to compare")
    a = p.parse_args(argv)
    failed = False
    with tempfile.TemporaryDirectory(prefix="same-bits-") as tmp:
        tmp = Path(tmp)
        ref_source = export(a.ref, tmp)
        for config in a.configs:
            train(ref_source, config, tmp / f"ref-{config}")
            train(ROOT, config, tmp / f"tree-{config}")
            diff = differences(tmp / f"ref-{config}", tmp / f"tree-{config}", a.tables)
            failed |= bool(diff)
            print(f"{config}: " + ("IDENTICAL" if not diff else "DIFFERENT in " + ", ".join(diff)), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
