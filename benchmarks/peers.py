"""Side-by-side training throughput: vbdsqn_jax against rejax and Stable-Baselines3.

One command, one invocation, every system doing the same work (CartPole-v1, MLP
2x100 ReLU, Adam lr 1e-4, batch 32 or 64, buffer 10,000, hard target copy every 300
steps, one gradient update per env step, one env per run, DQN target), plus the
machine's roofline (benchmarks/roofline.py), so that every ratio in the table comes
from the same minutes on this noisy machine.

Each system runs in its own subprocess (rejax in its own venv, created here on first
use, because rejax 0.1.3 needs gymnax 0.0.9 while vbdsqn_jax needs gymnax 1.x):

  rejax           rejax 0.1.3 DQN, `jax.vmap(algo.train)`, 2x100 ReLU agent swapped in
  rejax+uniform   the same with its weighted sampler monkeypatched to uniform randint
  sb3 (N threads) SB3 DQN, one run, torch with N threads
  sb3 x2 procs    two single-thread SB3 runs at once (how one would fill 2 cores)
  vbdsqn_jax      our trainer, DQN and VBDSQN, runs vmapped (`make_experiment`)

Timing, for every system: compile (or model set-up) is timed apart; one warm-up
chunk fills the replay buffer past learning starts and is excluded; then `--repeats`
timed chunks of the same length continue the run; medians are reported. Every timed
env step does one gradient update, so updates/s = env-steps/s in the timed region.

Usage:
  .venv/bin/python benchmarks/peers.py                  # batch 32, runs 1/10/30
  .venv/bin/python benchmarks/peers.py --batch 64
  .venv/bin/python benchmarks/peers.py --quick          # minutes, for checking the harness
Results: benchmarks/results/peers-b{batch}.{md,json,png}
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
VENVS = HERE / ".venvs"
RESULTS = HERE / "results"

sys.path.insert(0, str(HERE))
import roofline  # noqa: E402

ALL_SYSTEMS = ("rejax", "rejax+uniform", "sb3", "sb3x2", "vbdsqn-dqn", "vbdsqn-vbdsqn")
# Also accepted: "vbdsqn-ALG/N", our trainer on N devices (default --devices), and
# "REF:vbdsqn-ALG", our trainer as committed at git ref REF (e.g.
# "main:vbdsqn-vbdsqn"), exported with `git archive` and put first on PYTHONPATH, so
# a change can be compared with its baseline in the same invocation; "vbdsqn-ALG+rolled"
# runs it without the opt-in unrolled PRNG lowering (JAX's default on CPU).


# ----------------------------------------------------------------------------- venvs


def rejax_python() -> Path:
    """The rejax venv's python, creating the venv on first use (same jax as ours)."""
    import jax

    reqs = ["rejax==0.1.3", "gymnax==0.0.9", f"jax=={jax.__version__}", f"jaxlib=={jax.__version__}"]
    venv = VENVS / "rejax"
    marker = venv / "peers-requirements.txt"
    py = venv / "bin" / "python"
    if py.exists() and marker.exists() and marker.read_text().split() == reqs:
        return py
    print(f"[peers] creating {venv} with {' '.join(reqs)}", flush=True)
    subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True)
    subprocess.run([str(py), "-m", "pip", "install", "-q", *reqs], check=True)
    marker.write_text("\n".join(reqs))
    return py


# ----------------------------------------------------------------------------- running workers


def _parse(out: str) -> list[dict]:
    return [json.loads(line[len("@@RESULT "):]) for line in out.splitlines() if line.startswith("@@RESULT ")]


def source_at(ref: str) -> Path:
    """src/ of this repository at git `ref`, exported under benchmarks/.venvs/ (ignored by git)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", ref], check=True, capture_output=True,
                         text=True).stdout.strip()
    dest = VENVS / f"src-{sha}"
    if not (dest / "src" / "vbdsqn_jax").exists():
        dest.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", sha, "src"], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest / "src"


def run_worker(python: Path, script: str, args: dict, timeout: float = 1800, pythonpath: Path | None = None) -> list[dict]:
    cmd = [str(python), str(HERE / script), json.dumps(args)]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    if pythonpath is not None:
        env["PYTHONPATH"] = f"{pythonpath}{os.pathsep}{env.get('PYTHONPATH', '')}"
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=HERE)
    recs = _parse(p.stdout)
    if p.returncode != 0 or not recs:
        tail = "\n".join((p.stdout + p.stderr).splitlines()[-15:])
        print(f"[peers] {script} {args.get('runs')} runs failed (rc {p.returncode}):\n{tail}", flush=True)
        return [{"system": script, "runs": args.get("runs"), "error": tail}]
    for r in recs:
        r["process_s"] = time.perf_counter() - t0
    return recs


def run_parallel(python: Path, script: str, arg_list: list[dict], timeout: float = 1800) -> list[dict]:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    procs = [
        subprocess.Popen([str(python), str(HERE / script), json.dumps(a)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=HERE)
        for a in arg_list
    ]
    out = []
    for p in procs:
        so, se = p.communicate(timeout=timeout)
        recs = _parse(so)
        if p.returncode != 0 or not recs:
            out.append({"error": "\n".join((so + se).splitlines()[-15:])})
        out.extend(recs)
    return out


def chunk_for(runs: int, work: int, min_chunk: int) -> int:
    return max(min_chunk, work // runs)


def log(rec: dict) -> None:
    if "error" in rec:
        return
    print(
        f"[peers] {rec['system']:<16} {rec.get('algorithm', ''):<7} runs {rec['runs']:>3} batch {rec['batch']}: "
        f"{rec['env_steps_per_s']:>9,.0f} env-steps/s summed  (compile {rec['compile_s']:.1f}s, "
        f"load {rec['loadavg'][0]:.2f})",
        flush=True,
    )


# ----------------------------------------------------------------------------- the comparison


def common(a) -> dict:
    return {
        "batch": a.batch,
        "buffer_size": 10_000,
        "lr": 1e-4,
        "target_period": 300,
        "hidden": [100, 100],
        "learning_starts": a.learning_starts,
        "repeats": a.repeats,
    }


def run_ours(sysname: str, runs: int, chunk: int, common: dict, a) -> list[dict]:
    """Records of our trainer for `[REF:]vbdsqn-ALG[/DEVICES]` at `runs` runs."""
    ref, _, name = sysname.rpartition(":")
    name, _, dev = name.partition("/")  # "vbdsqn-vbdsqn/1": on one device
    rolled = name.endswith("+rolled")  # "vbdsqn-vbdsqn+rolled": JAX's default PRNG lowering
    args = {**common, "runs": runs, "chunk": chunk, "algorithm": name.removesuffix("+rolled").split("-", 1)[1],
            "matmul_dtype": a.matmul_dtype, "devices": int(dev) if dev else a.devices,
            "threefry": "rolled" if rolled else "unrolled"}
    recs = run_worker(Path(sys.executable), "_peer_vbdsqn.py", args, pythonpath=source_at(ref) if ref else None)
    for r in recs:
        if ref and "error" not in r:
            r["system"] += f"@{ref}"
    return recs


def run_all(a) -> dict:
    res: dict = {
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "processor": _cpu_name()},
        "args": vars(a),
        "uptime_before": _uptime(),
        "records": [],
    }
    if not a.no_roofline:
        print("[peers] roofline ...", flush=True)
        res["roofline"] = roofline.measure(quick=a.quick)
        print(roofline.to_markdown(res["roofline"]), flush=True)
    runs_list = [int(x) for x in a.runs.split(",")]
    systems = a.systems.split(",")
    c = common(a)

    for sysname in systems:
        if sysname in ("rejax", "rejax+uniform"):
            py = rejax_python()
            for runs in runs_list:
                args = {**c, "runs": runs, "chunk": chunk_for(runs, a.work, a.min_chunk),
                        "sampler": "stock" if sysname == "rejax" else "uniform"}
                for r in run_worker(py, "_peer_rejax.py", args):
                    log(r)
                    res["records"].append(r)
        elif sysname == "sb3":
            for threads in [int(x) for x in a.sb3_threads.split(",")]:
                args = {**c, "threads": threads, "chunk": a.sb3_chunk, "warmup": 500, "runs": 1}
                for r in run_worker(Path(sys.executable), "_peer_sb3.py", args):
                    log(r)
                    res["records"].append(r)
        elif sysname == "sb3x2":
            args = [{**c, "threads": 1, "chunk": a.sb3_chunk, "warmup": 500, "runs": 1, "seed": s} for s in (0, 1)]
            recs = run_parallel(Path(sys.executable), "_peer_sb3.py", args)
            ok = [r for r in recs if "error" not in r]
            if len(ok) == 2:
                r = {**ok[0], "system": "sb3 x2 procs", "runs": 2,
                     "env_steps_per_s": sum(x["env_steps_per_s"] for x in ok),
                     "updates_per_s": sum(x["updates_per_s"] for x in ok),
                     "loadavg": [min(x["loadavg"][0] for x in ok), max(x["loadavg"][1] for x in ok)]}
                r["s_per_run_million_steps"] = 1e6 / r["env_steps_per_s"]
                log(r)
                res["records"].append(r)
            else:
                res["records"].extend(recs)
        elif sysname.split(":")[-1].startswith("vbdsqn-"):
            for runs in runs_list:
                for r in run_ours(sysname, runs, chunk_for(runs, a.work, a.min_chunk), c, a):
                    log(r)
                    res["records"].append(r)
        else:
            raise SystemExit(f"peers.py: --systems: unknown system {sysname!r}; allowed: {', '.join(ALL_SYSTEMS)}.")

    if a.scaling:
        res["scaling"] = []
        for sysname in a.scaling_systems.split(","):
            for runs in [int(x) for x in a.scaling.split(",")]:
                chunk = chunk_for(runs, a.work, a.min_chunk)
                if sysname.split(":")[-1].startswith("vbdsqn-"):
                    recs = run_ours(sysname, runs, chunk, c, a)
                else:
                    args = {**c, "runs": runs, "chunk": chunk,
                            "sampler": "stock" if sysname == "rejax" else "uniform"}
                    recs = run_worker(rejax_python(), "_peer_rejax.py", args)
                for r in recs:
                    log(r)
                    res["scaling"].append(r)
    res["uptime_after"] = _uptime()
    res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    return res


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return f"load average {os.getloadavg()}"


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


# ----------------------------------------------------------------------------- reporting


def fraction_of_roofline(rec: dict, roof: dict | None) -> float | None:
    if not roof or "error" in rec:
        return None
    fl = roofline.update_flops(batch=rec["batch"])
    per = fl.vbdsqn_per_update if rec.get("algorithm") == "vbdsqn" else fl.dqn_per_update
    return rec["updates_per_s"] * per / 1e9 / roof["roofline_f32_gflops"]


def to_markdown(res: dict) -> str:
    a = res["args"]
    roof = res.get("roofline")
    L = [
        f"## peers.py, batch {a['batch']} — {res['started']}",
        "",
        f"Machine: {res['machine']['cpus']} CPUs, {res['machine']['processor']}.  ",
        f"Load: before `{res['uptime_before']}`; after `{res['uptime_after']}`.  ",
        f"Repeats {a['repeats']} (medians), chunk = max({a['min_chunk']}, {a['work']} / runs) env steps per run "
        f"(SB3: {a['sb3_chunk']}), learning starts {a['learning_starts']} (inside the excluded warm-up chunk).",
        "",
        "| system | algorithm | runs | env-steps/s summed | updates/s summed | s per run-million-steps "
        "| f32 roofline fraction | compile s | load | env-steps per CPU-s (CPU/wall) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["records"]:
        if "error" in r:
            L.append(f"| {r.get('system')} | | {r.get('runs')} | failed | | | | | | |")
            continue
        fr = fraction_of_roofline(r, roof)
        L.append(
            f"| {r['system']} | {r['algorithm']} | {r['runs']} | {r['env_steps_per_s']:,.0f} "
            f"({r.get('env_steps_per_s_min', r['env_steps_per_s']):,.0f}–{r.get('env_steps_per_s_max', r['env_steps_per_s']):,.0f}) "
            f"| {r['updates_per_s']:,.0f} | {r['s_per_run_million_steps']:,.0f} "
            f"| {'' if fr is None else f'{fr:.3f}'} | {r['compile_s']:.1f} | {r['loadavg'][0]:.2f}–{r['loadavg'][1]:.2f} "
            f"| {_cpu_cell(r)} |"
        )
    sb3 = [r for r in res["records"] if r.get("system") == "sb3 (1 thread)" and "error" not in r]
    if sb3:
        t = sb3[0]["s_per_run_million_steps"]
        L += ["", f"SB3, 10 sequential runs of 1M steps (derived from the 1-thread run, not measured): "
                  f"{10 * t:,.0f} s = {10 * t / 3600:.1f} h."]
    if roof:
        L += ["", f"f32 roofline: {roof['roofline_f32_gflops']:.0f} GFLOP/s = "
                  f"{roofline.roofline_updates_per_s(roof['roofline_f32_gflops'], a['batch'], 'dqn'):,.0f} DQN updates/s or "
                  f"{roofline.roofline_updates_per_s(roof['roofline_f32_gflops'], a['batch'], 'vbdsqn'):,.0f} VBDSQN updates/s "
                  f"at batch {a['batch']} (FLOPs per update: {roofline.update_flops(batch=a['batch']).dqn_per_update:,} DQN, "
                  f"{roofline.update_flops(batch=a['batch']).vbdsqn_per_update:,} VBDSQN).",
              "", roofline.to_markdown(roof)]
    if res.get("scaling"):
        L += ["", "Scaling with runs:", "", "| system | runs | env-steps/s summed | per run | compile s |", "|---|---|---|---|---|"]
        for r in res["scaling"]:
            if "error" not in r:
                L.append(f"| {r['system']} {r['algorithm']} | {r['runs']} | {r['env_steps_per_s']:,.0f} | "
                         f"{r['env_steps_per_s'] / r['runs']:,.0f} | {r['compile_s']:.1f} |")
    return "\n".join(L) + "\n"


def _cpu_cell(r: dict) -> str:
    if "env_steps_per_cpu_s" not in r:
        return ""
    return f"{r['env_steps_per_cpu_s']:,.0f} ({r['cpu_per_wall']:.2f})"


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [r for r in res["records"] if "error" not in r]
    scaling = [r for r in res.get("scaling", []) if "error" not in r]
    ncol = 2 if scaling else 1
    fig, axes = plt.subplots(1, ncol, figsize=(7.5 * ncol, max(4.8, 0.3 * len(recs) + 1.5)), squeeze=False)
    ax = axes[0, 0]
    labels = [f"{r['system']} {r['algorithm']} ×{r['runs']}" for r in recs]
    vals = [r["env_steps_per_s"] for r in recs]
    colors = [_color(r["system"]) for r in recs]
    ax.barh(range(len(vals)), vals, color=colors)
    ax.set_yticks(range(len(vals)), labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("env-steps/s summed over runs (= gradient updates/s), log scale")
    for i, v in enumerate(vals):
        ax.text(v, i, f" {v:,.0f}", va="center", fontsize=7)
    roof = res.get("roofline")
    b = res["args"]["batch"]
    if roof:
        ru = roofline.roofline_updates_per_s(roof["roofline_f32_gflops"], b, "dqn")
        ax.axvline(ru, color="k", ls="--", lw=1)
        # At the top, beside the first bars: the fastest bars come last and reach toward the line.
        ax.text(ru, -0.45, f"f32 roofline \n{ru:,.0f} DQN upd/s ", fontsize=7, ha="right", va="top")
    ax.set_title(f"CartPole-v1, 2×100 ReLU, batch {b} — {res['started']}", fontsize=9)
    if scaling:
        ax = axes[0, 1]
        # One line per system: ours runs 1 run on one device and more on all of them,
        # so the device suffix is folded into the label, not a second series.
        def series(r):
            return re.sub(r" \(\d+ dev\)", "", r["system"]), r["algorithm"]

        for name in sorted({series(r) for r in scaling}):
            rs = sorted((r for r in scaling if series(r) == name), key=lambda r: r["runs"])
            devs = sorted({m.group(1) for r in rs if (m := re.search(r"\((\d+) dev\)", r["system"]))})
            label = " ".join(name) + (f" (1 run: 1 device, more: {'/'.join(devs)})" if devs else "")
            ax.plot([r["runs"] for r in rs], [r["env_steps_per_s"] for r in rs], "o-", label=label,
                    color=_color(name[0]))
        if roof:
            ax.axhline(roofline.roofline_updates_per_s(roof["roofline_f32_gflops"], b, "vbdsqn"), color="k", ls="--",
                       lw=1, label="f32 roofline (VBDSQN FLOPs)")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("runs (vmapped)")
        ax.set_ylabel("env-steps/s summed")
        ax.legend(fontsize=7)
        ax.set_title("scaling with the number of runs", fontsize=9)
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _color(system: str) -> str:
    if "@" in system:
        return "tab:cyan"
    return {"rejax": "tab:orange", "rejax+uniform": "tab:red", "sb3 (1 thread)": "tab:gray",
            "sb3 (2 threads)": "tab:gray", "sb3 x2 procs": "silver"}.get(system, "tab:blue")


def replot(json_path: str) -> None:
    """Redraws the PNG and the markdown of a results JSON (after a change to the report code)."""
    path = Path(json_path)
    res = json.loads(path.read_text())
    path.with_suffix(".md").write_text(to_markdown(res))
    plot(res, path.with_suffix(".png"))


def main(argv=None):
    if argv is None and len(sys.argv) == 3 and sys.argv[1] == "--replot":
        return replot(sys.argv[2])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--batch", type=int, default=32, choices=(32, 64))
    p.add_argument("--runs", default="1,10,30", help="comma-separated run counts (default 1,10,30)")
    p.add_argument("--systems", default=",".join(ALL_SYSTEMS), help=f"comma-separated, of {', '.join(ALL_SYSTEMS)}")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--work", type=int, default=40_000, help="summed env steps per timed chunk (default 40000)")
    p.add_argument("--min-chunk", type=int, default=2_000, help="fewest env steps per run per chunk")
    p.add_argument("--sb3-chunk", type=int, default=5_000)
    p.add_argument("--sb3-threads", default="1,2", help="torch thread counts for the single SB3 run")
    p.add_argument("--learning-starts", type=int, default=1_000)
    p.add_argument("--scaling", default="", help="run counts for the scaling plot, e.g. 1,2,4,8,16,32,64")
    p.add_argument("--scaling-systems", default="vbdsqn-vbdsqn,rejax+uniform")
    p.add_argument("--matmul-dtype", default="float32", choices=("float32", "bfloat16"))
    p.add_argument("--devices", type=int, default=0,
                   help="devices vbdsqn_jax splits its runs over (0: one per core, 1: a single device)")
    p.add_argument("--no-roofline", action="store_true")
    p.add_argument("--quick", action="store_true", help="1 repeat, small chunks: checks the harness, not the numbers")
    p.add_argument("--tag", default="", help="suffix for the result file names")
    a = p.parse_args(argv)
    if a.quick:
        a.repeats, a.work, a.min_chunk, a.sb3_chunk = 1, 4_000, 1_000, 1_000
        a.learning_starts = min(a.learning_starts, 500)
    if a.min_chunk < a.learning_starts:
        raise SystemExit("peers.py: --min-chunk must be at least --learning-starts, so the warm-up chunk fills the buffer.")
    res = run_all(a)
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = RESULTS / f"peers-b{a.batch}{a.tag}"
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1))
    md = to_markdown(res)
    stem.with_suffix(".md").write_text(md)
    plot(res, stem.with_suffix(".png"))
    print(md)
    print(f"[peers] wrote {stem}.{{md,json,png}}")


if __name__ == "__main__":
    main()
