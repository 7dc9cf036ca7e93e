"""Which MountainCar runs ever found the goal, from a run directory's tables.

    python docs/results/goal_runs.py docs/results/mountaincar-paper [--cap 200]

A MountainCar episode that ends before the episode cap ended at the goal (the env's
only termination). Per algorithm and τ this prints how many runs never ended a
training episode at the goal, how many score the cap's return (−cap: every
evaluation of Table 2's window failed), and the mean score of the runs that do not.
"""

import argparse

import pandas as pd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--cap", type=int, default=200, help="the run's episode cap")
    args = parser.parse_args()

    episodes = pd.read_parquet(f"{args.run_dir}/episodes.parquet")
    scores = pd.read_csv(f"{args.run_dir}/tables/scores.csv")
    scores["tau"] = scores["tau"].fillna(0.0)  # DQN and DSN have no τ
    first_goal = episodes[episodes["length"] < args.cap].groupby("run")["episode"].min()
    scores["goal_in_training"] = scores["run"].isin(first_goal.index)
    scores["stuck"] = scores["score"] <= -args.cap

    table = scores.groupby(["label", "tau"]).agg(
        runs=("run", "size"),
        no_training_goal=("goal_in_training", lambda x: int((~x).sum())),
        score_is_cap=("stuck", "sum"),
        score=("score", "mean"),
        score_of_the_others=("score", lambda x: x[x > -args.cap].mean()),
    )
    print(table.round(1).to_string())
    per_run = episodes.groupby("run")["episode"].max()
    print(
        f"\nall: {len(scores)} runs, {int((~scores['goal_in_training']).sum())} never end a "
        f"training episode at the goal, {int(scores['stuck'].sum())} score {-args.cap}; "
        f"first training goal at episode {first_goal.min()}–{first_goal.max()} "
        f"(median {first_goal.median():.0f}); training episodes per run {per_run.min()}–{per_run.max()}"
    )


if __name__ == "__main__":
    main()
