"""The smoke config's many-chunk run, which the resume, signal, checkpoint and
re-scoring tests compare against, and the helpers that train it."""

from pathlib import Path

from vbdsqn_jax.sweep import main

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
# Many short chunks, so a signal sent after the first checkpoint lands mid-run.
MANY_CHUNKS = ["total_steps=1200", "chunk_steps=40"]
QUIET = ["--no-progress", "--no-report"]


def train_reference(run_dir: Path, chunks: list[str] = MANY_CHUNKS) -> Path:
    """The smoke config with `chunks` (its steps and chunk size), trained without
    interruption."""
    assert main([str(SMOKE), "--set", *chunks, "--out", str(run_dir), *QUIET]) == 0
    return run_dir


def train_stopped(run_dir: Path, chunks: int = 3) -> Path:
    """The same run stopped after `chunks` chunks (a checkpoint and its previous one)."""
    assert main([str(SMOKE), "--set", *MANY_CHUNKS, "--out", str(run_dir), *QUIET, "--stop-after-chunks", str(chunks)]) == 130
    return run_dir
