"""`python -m vbdsqn_jax.merge OUT SHARD [SHARD ...]`: join seed shards into one run directory.

An experiment too long for one sitting can be trained as shards that each finish
on their own: the same config with `first_seed` and `seeds` picking a slice of the
seeds, e.g.

    python -m vbdsqn_jax.sweep configs/lunar-10k-episodes.yaml --set first_seed=0 seeds=2 --out runs/s0
    python -m vbdsqn_jax.sweep configs/lunar-10k-episodes.yaml --set first_seed=2 seeds=2 --out runs/s2
    python -m vbdsqn_jax.merge runs/lunar-10k runs/s0 runs/s2

A run's keys come from the root seed and its run seed alone (`train.run_keys`), so
seed s trains the same way in any shard. The merged directory is what one sweep of
the union of seeds writes: its config (seeds and first_seed spanning the shards),
the three tables and `policies.npz` in that sweep's run order, `status.json` with
the shards' summed wall time, `rescored.csv` when every shard has been re-scored
alike, and the report. Shards must be finished, trained under the same config but
for their seeds and layout (SHARD_KEYS), and together hold a contiguous range of
seeds with none twice.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from vbdsqn_jax.config import Config
from vbdsqn_jax.rundir import (CONFIG, DIAGNOSTICS, EPISODES, EVALUATIONS, LOCK, POLICIES, RESCORED, STATUS,
                               RunDirError, RunTables, atomic_write, load_policies, load_tables, save_frames,
                               save_policies)
from vbdsqn_jax.runs import run_specs

# Keys that may differ between shards: which seeds a shard holds and how its runs
# were laid out on the machine, never how a run trains.
SHARD_KEYS = frozenset({"name", "seeds", "first_seed", "devices", "chunk_steps", "eval_slots", "episode_slots"})
EXIT_USAGE = 2


def _run_key(spec) -> tuple:
    return spec.algorithm, spec.tau, spec.seed


def merged_config(configs: Sequence[Config], name: str | None = None) -> Config:
    """The config of one sweep over the union of the shards' seeds.

    Raises RunDirError when the shards differ in a key outside SHARD_KEYS, hold a
    seed twice, or leave a gap in the seed range.
    """
    first = configs[0]
    protocol = {k: v for k, v in first.to_dict().items() if k not in SHARD_KEYS}
    for i, c in enumerate(configs[1:], start=1):
        other = {k: v for k, v in c.to_dict().items() if k not in SHARD_KEYS}
        differ = sorted(k for k in protocol if protocol[k] != other[k])
        if differ:
            raise RunDirError(f"shard {i + 1} ({c.name}) was trained with other {', '.join(differ)} than shard 1 "
                              f"({first.name}); shards may differ only in {', '.join(sorted(SHARD_KEYS))}.")
    owner: dict[int, int] = {}
    for i, c in enumerate(configs):
        for s in range(c.first_seed, c.first_seed + c.seeds):
            if s in owner:
                raise RunDirError(f"seed {s} is in shard {owner[s] + 1} and in shard {i + 1}; give each seed once.")
            owner[s] = i
    low, high = min(owner), max(owner)
    gaps = [s for s in range(low, high + 1) if s not in owner]
    if gaps:
        raise RunDirError(f"no shard holds seed {gaps[0]} (the shards hold seeds {low}–{high} with gaps); "
                          "merge shards whose seeds form one contiguous range.")
    return first.replace(name=name or first.name, first_seed=low, seeds=high - low + 1)


def _placement(shard: Config, merged: Config) -> np.ndarray:
    """int [shard runs]: each shard run's index among the merged runs."""
    index = {_run_key(spec): spec.index for spec in run_specs(merged)}
    return np.array([index[_run_key(spec)] for spec in run_specs(shard)], dtype=np.int64)


def _merge_frames(frames: Sequence[pd.DataFrame], places: Sequence[np.ndarray]) -> pd.DataFrame:
    """The shards' rows with `run` renumbered to the merged order, sorted by run
    (each run's rows keep their order)."""
    parts = [f.assign(run=p[f["run"].to_numpy()]) for f, p in zip(frames, places)]
    return pd.concat(parts, ignore_index=True).sort_values("run", kind="stable", ignore_index=True)


def _merge_policies(shards: Sequence[Path], places: Sequence[np.ndarray], runs: int):
    """The params pytree of every merged run (leaves [runs, ...])."""
    import jax

    trees = [load_policies(d) for d in shards]
    missing = [str(d) for d, t in zip(shards, trees) if t is None]
    if missing:
        raise RunDirError(f"{missing[0]} has no {POLICIES}; merge finished shards only.")

    def place(*leaves):
        out = np.zeros((runs, *leaves[0].shape[1:]), leaves[0].dtype)
        for leaf, p in zip(leaves, places):
            out[p] = leaf
        return out

    try:
        return jax.tree.map(place, *trees)
    except ValueError as err:
        raise RunDirError(f"the shards' {POLICIES} hold different networks ({err}).") from None


def _read_status(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / STATUS).read_text())
    except (OSError, ValueError):
        return {}


def _merged_status(shards: Sequence[Path], configs: Sequence[Config], statuses: Sequence[dict], merged: Config) -> dict:
    def total(key):
        values = [s.get(key) for s in statuses]
        return None if any(v is None for v in values) else round(sum(values), 3)

    return {
        "complete": True,
        "env_step": max(s.get("env_step", 0) for s in statuses),
        "total_steps": merged.total_steps,
        "episodes": min(s.get("episodes", 0) for s in statuses),
        "total_episodes": merged.total_episodes,
        "runs": len(run_specs(merged)),
        "chunks": sum(s.get("chunks", 0) for s in statuses),
        # The shards ran one after another: the wall time of the whole is their sum.
        "elapsed_s": total("elapsed_s"),
        "compile_s": total("compile_s"),
        "cpus": list(dict.fromkeys(c for s in statuses for c in s.get("cpus", []))),
        "shards": [{"dir": d.name, "first_seed": c.first_seed, "seeds": c.seeds, "elapsed_s": s.get("elapsed_s"),
                    "cpus": s.get("cpus", [])} for d, c, s in zip(shards, configs, statuses)],
    }


def _merge_rescored(shards: Sequence[Path], places: Sequence[np.ndarray]) -> pd.DataFrame | None:
    """The shards' rescored.csv joined, when every shard has one with the same
    columns and episode count; else None (re-score the merged directory)."""
    paths = [d / RESCORED for d in shards]
    if not all(p.is_file() for p in paths):
        return None
    frames = [pd.read_csv(p) for p in paths]
    columns, episodes = list(frames[0].columns), set(frames[0]["episodes"])
    if any(list(f.columns) != columns or set(f["episodes"]) != episodes for f in frames):
        return None
    return _merge_frames(frames, places)


def merge(out: str | Path, shards: Sequence[str | Path], *, name: str | None = None, force: bool = False,
          write_report: bool = True) -> Path:
    """Writes the run directory `out` that joins finished seed `shards`; returns its path.

    Raises RunDirError (one sentence) for shards that cannot be joined or an `out`
    that exists (without `force`) or is one of the shards.
    """
    out, shards = Path(out), [Path(d) for d in shards]
    if len(set(d.resolve() for d in shards)) < len(shards):
        raise RunDirError("a shard is given twice; give each shard directory once.")
    if out.exists() and out.resolve() in {d.resolve() for d in shards}:
        raise RunDirError(f"{out} is one of the shards; write the merged directory elsewhere.")
    tables: list[RunTables] = [load_tables(d) for d in shards]
    statuses = [_read_status(d) for d in shards]
    for d, s in zip(shards, statuses):
        if not s.get("complete"):
            raise RunDirError(f"{d} has not finished training (its {STATUS} does not say complete); "
                              f"finish it with `python -m vbdsqn_jax.sweep --resume {d}` first.")
    merged = merged_config([t.config for t in tables], name)
    places = [_placement(t.config, merged) for t in tables]
    runs = len(run_specs(merged))
    params = _merge_policies(shards, places, runs)
    rescored = _merge_rescored(shards, places)
    if out.exists() and any(out.iterdir()):
        if not force:
            raise RunDirError(f"{out} already exists; use --force to overwrite it.")
        if (out / LOCK).exists() or not (out / CONFIG).is_file():
            raise RunDirError(f"{out} is not a finished run directory; --force overwrites only a run directory.")
        shutil.rmtree(out)
    frames = {name_: _merge_frames([getattr(t, attr) for t in tables], places)
              for name_, attr in ((EVALUATIONS, "evaluations"), (EPISODES, "episodes"), (DIAGNOSTICS, "diagnostics"))}
    shard_list = ", ".join(f"{d.name} (seeds {t.config.first_seed}–{t.config.first_seed + t.config.seeds - 1})"
                           for d, t in zip(shards, tables))
    save_frames(out, merged, frames, header=f"# merged from seed shards: {shard_list}\n")
    save_policies(out, params)
    status = _merged_status(shards, [t.config for t in tables], statuses, merged)
    atomic_write(out / STATUS, lambda p: p.write_text(json.dumps(status, indent=2) + "\n"))
    if rescored is not None:
        rescored.to_csv(out / RESCORED, index=False)
    if write_report:
        from vbdsqn_jax import report  # matplotlib only when a report is wanted

        report.write_report(out)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vbdsqn_jax.merge",
                                     description="Join finished seed shards (the same config with other first_seed/seeds) "
                                                 "into one run directory, as one sweep of all their seeds writes it.")
    parser.add_argument("out", help="the merged run directory to write")
    parser.add_argument("shards", nargs="+", help="finished run directories of the same config, each with its own seeds")
    parser.add_argument("--name", help="the merged experiment's name (default: the first shard's)")
    parser.add_argument("--force", action="store_true", help="overwrite OUT if it is a run directory")
    parser.add_argument("--no-report", action="store_true", help="skip writing report.md and the figures")
    args = parser.parse_args(argv)
    try:
        out = merge(args.out, args.shards, name=args.name, force=args.force, write_report=not args.no_report)
    except RunDirError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    status = _read_status(out)
    seeds = [entry["first_seed"] + i for entry in status["shards"] for i in range(entry["seeds"])]
    print(f"{out}: {status['runs']} runs, seeds {min(seeds)}–{max(seeds)}, from {len(args.shards)} shards"
          + ("" if (out / RESCORED).is_file() else "; re-score it with `python -m vbdsqn_jax.evaluate` if needed"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
