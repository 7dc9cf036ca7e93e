"""The smoke config's many-chunk run, which the resume, signal, checkpoint and
re-scoring tests compare against, and the helpers that train it."""

from pathlib import Path

from vbdsqn_jax.sweep import main

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
# Many short chunks (15), so a signal sent after the first checkpoint lands mid-run. Each
# chunk costs the host ~0.1 s (checkpoint, curves, records) whatever its steps, so
# more chunks cost time without covering more: 600 steps hold ~30 training episodes and
# 3 evaluations a run.
MANY_CHUNKS = ["total_steps=600", "chunk_steps=40"]
QUIET = ["--no-progress", "--no-report"]


def train_reference(run_dir: Path) -> Path:
    """The smoke config with MANY_CHUNKS, trained without interruption."""
    assert main([str(SMOKE), "--set", *MANY_CHUNKS, "--out", str(run_dir), *QUIET]) == 0
    return run_dir


def train_stopped(run_dir: Path, chunks: int = 3) -> Path:
    """The same run stopped after `chunks` chunks (a checkpoint and its previous one)."""
    assert main([str(SMOKE), "--set", *MANY_CHUNKS, "--out", str(run_dir), *QUIET, "--stop-after-chunks", str(chunks)]) == 130
    return run_dir
