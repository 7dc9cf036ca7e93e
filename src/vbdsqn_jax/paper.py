"""The numbers the paper reports (Tables 2 and 3), as printed, for side-by-side tables.

Nothing here is measured by this library. The paper's LunarLander-v2 row is the
reference for our LunarLander-v3 (gymnasium renamed the task; see
`docs/readings.md`).
"""

from __future__ import annotations

# Table 2: "The mean score and standard deviation of DQN, DSN, and VBDSQN" after
# convergence, and the score of a random policy. (mean, std) per algorithm label.
TABLE2: dict[str, dict[str, tuple[float, float | None]]] = {
    "CartPole-v1": {"Random": (9.6, None), "DQN": (907.4, 24.2), "DSN": (918.9, 39.9), "VBDSQN": (992.3, 21.2)},
    "MountainCar-v0": {"Random": (-600.0, None), "DQN": (-131.7, 11.3), "DSN": (-149.1, 18.7), "VBDSQN": (-114.3, 9.9)},
    "LunarLander-v2": {"Random": (-226.7, None), "DQN": (175.2, 67.1), "DSN": (188.9, 25.7), "VBDSQN": (248.2, 21.0)},
}

# Table 3: "(H, significance)" of the one-sided tests S_X < S_VBDSQN at α = 0.05.
# The paper prints H = 1 (reject) for CartPole-v1 with significance 0.17 and 0.28,
# which is not a rejection at α = 0.05 if the second number is a p-value; we quote
# the numbers as printed and call them the paper's "significance".
TABLE3: dict[str, dict[str, tuple[int, float]]] = {
    "CartPole-v1": {"DQN": (1, 0.1728), "DSN": (1, 0.2822)},
    "MountainCar-v0": {"DQN": (1, 6.2028e-06), "DSN": (1, 9.0667e-09)},
    "LunarLander-v2": {"DQN": (1, 2.5812e-05), "DSN": (1, 4.7418e-10)},
}
TABLE3_ALPHA = 0.05

# What we can say about the paper's Random column, printed under Table 2.
RANDOM_NOTES: dict[str, str] = {
    "CartPole-v1": (
        "The paper's Random 9.6 is below what uniformly random actions score (about 20–22) and close to a policy that "
        "always takes the same action (about 9.3), which is what an untrained greedy network usually does; the paper "
        "does not say which it measured."
    ),
    "MountainCar-v0": (
        "The paper's Random −600.0 is what uniformly random actions score under a 600-step cap (they never reach the "
        "flag in 600 steps), the cap `configs/mountaincar.yaml` uses; under gymnasium's 200-step cap every episode "
        "scores at least −200."
    ),
}

# Which of the paper's figures a run directory's figures correspond to.
FIGURES: dict[str, dict[str, int]] = {
    "CartPole-v1": {"curve": 3, "tau": 8},
    "MountainCar-v0": {"curve": 5, "tau": 9},
    "LunarLander-v2": {"curve": 7, "tau": 10},
}

# Runs per algorithm in the paper (Section 3).
RUNS = {"CartPole-v1": 10, "MountainCar-v0": 10, "LunarLander-v2": 20}


def paper_env(env_name: str) -> str | None:
    """The paper's task for one of our env names (`EnvSpec.paper_name`: LunarLander-v3
    -> LunarLander-v2); None for an env that is not one of the paper's."""
    from vbdsqn_jax import envs

    registered = envs.find(env_name)
    return None if registered is None else registered.paper_name
