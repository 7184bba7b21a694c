"""The paper's experiments as presets: algorithms, figures and budgets.

The paper ("Reinforcement Learning for Underwater Communication", Pegg, Aggarwal and Li) compares
four agents, labelled as in its legends: "DQN" and "Noisy" (sequential, one process) and
"Distributed" and "Distributed Noisy" (Ape-X on Ray). Their names in commands, folders and tables
are those of the runs: the algorithm (``dqn``, ``noisy``), and ``-apex`` after it when it is
distributed (``dqn-apex``; a run directory adds the actors, ``dqn-apex2``). Earlier versions
named the distributed two ``apex-dqn`` and ``apex-noisy``; those names are still read
(:func:`algorithm_key`, and the run folders of an earlier invocation). Its figures 4 to 7 train them on four
media; figure 7 first trains on the baseline and then fine-tunes on a double-speed layer.

A budget says how long each run trains. ``smoke`` is for tests (seconds a run, tiny games),
``short`` fits a figure with 3 seeds into 30 minutes on a 2-core machine with state observations,
``pixels`` a figure with 2 seeds on pixel observations into about an hour there,
``paper`` trains for episode counts read from the paper's text (its figures' axes are not in the
text: "noisy-net ... converges in about 300" episodes for figure 4, a 100-episode moving average
for figure 6, fine-tuning "converge[s] in about 15 to 30 episodes" for figure 7). The numbers are
in :data:`BUDGETS` and in ``apex-pong experiment --help``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Algorithm:
    """One of the paper's four agents."""

    key: str  # the --algos name: algo, with "-apex" when distributed
    label: str  # the paper's legend name
    algo: str  # TrainConfig.algo
    distributed: bool  # num_actors >= 1 (Ape-X) or 0 (sequential)


ALGORITHMS: dict[str, Algorithm] = {
    a.key: a
    for a in (
        Algorithm("dqn", "DQN", "dqn", False),
        Algorithm("noisy", "Noisy", "noisy", False),
        Algorithm("dqn-apex", "Distributed", "dqn", True),
        Algorithm("noisy-apex", "Distributed Noisy", "noisy", True),
        Algorithm("r2d2", "R2D2", "r2d2", False),
        Algorithm("r2d2-apex", "Distributed R2D2", "r2d2", True),
    )
}
ALGORITHM_KEYS = tuple(ALGORITHMS)
#: The paper's four agents: every figure's default (``pomdp`` adds R2D2's two).
PAPER_ALGORITHMS = ("dqn", "noisy", "dqn-apex", "noisy-apex")
#: The distributed algorithms' names before they followed the run directories' (still read).
OLD_KEYS = {"apex-dqn": "dqn-apex", "apex-noisy": "noisy-apex"}


def algorithm_key(name: str) -> str:
    """``name`` as an :data:`ALGORITHMS` key: an old name (``apex-dqn``) is read as its new one;
    any other name is returned as it is (and refused where it is checked)."""
    return OLD_KEYS.get(name, name)


def old_key(key: str) -> str | None:
    """The name an earlier version gave algorithm ``key`` (its run folders may still hold it)."""
    return next((old for old, new in OLD_KEYS.items() if new == key), None)


def label_of(algo: str, num_actors: int) -> str:
    """The paper's legend name of a run's (algo, num_actors)."""
    for a in ALGORITHMS.values():
        if a.algo == algo and a.distributed == (num_actors >= 1):
            return a.label
    return f"{algo} x{num_actors}"


@dataclass(frozen=True)
class Figure:
    """One experiment: the medium its runs train on and how its figure is drawn."""

    name: str
    env_preset: str
    window: int  # moving-average window of the figure (episodes)
    title: str
    pretrain_preset: str | None = None  # fig7: trained on this first, then fine-tuned
    shared_medium: bool = False  # fig6: distributed runs share one medium
    algos: tuple[str, ...] = PAPER_ALGORITHMS  # the default --algos
    # The observations its runs see, per the experiment's --obs (state or pixels): the same by
    # default; pomdp: the positions only for state (the medium's speed must be inferred).
    observations: dict[str, str] = field(default_factory=dict)
    # Frames stacked per TrainConfig.algo (empty: train's default for every algorithm).
    frame_stack: dict[str, int] = field(default_factory=dict)
    # Its pretraining runs are results of their own (pomdp: the changing medium is its first
    # question), summarized and drawn beside the fine-tuning; fig7's are fig4's.
    summarize_pretrain: bool = False

    def obs_of(self, obs: str) -> str:
        """The observation type its runs train on when the experiment's ``--obs`` is ``obs``."""
        return self.observations.get(obs, obs)


FIGURES: dict[str, Figure] = {
    f.name: f
    for f in (
        Figure("fig4", "baseline", 10, "Figure 4: baseline, no refraction"),
        Figure("fig5", "half-speed", 10, "Figure 5: refractive layer at half speed"),
        Figure(
            "fig6",
            "changing",
            100,
            "Figure 6: changing medium (random walk clipped to [0.5, 2])",
            shared_medium=True,
        ),
        Figure(
            "fig7",
            "double-speed",
            10,
            "Figure 7: fine-tuning from the baseline to a double-speed layer",
            pretrain_preset="baseline",
        ),
        Figure("scaling", "baseline", 10, "Scaling: actors vs time to a 10-episode average of +10"),
        # The full POMDP the paper leaves for later: the medium changes and the observations hide
        # its speed (state: positions only, no velocities; pixels as they are). R2D2 sees one frame
        # and keeps an LSTM state; DQN and noisy-net see 4 stacked frames, the paper's fix for a
        # hidden velocity. Then figure 7's question: fine-tuned on a double-speed layer.
        Figure(
            "pomdp",
            "double-speed",
            10,
            "POMDP: the medium hidden; the changing medium, then fine-tuned on a double-speed layer",
            pretrain_preset="changing",
            shared_medium=True,
            algos=("dqn", "noisy", "r2d2", "dqn-apex", "noisy-apex", "r2d2-apex"),
            observations={"state": "state-positions"},
            frame_stack={"dqn": 4, "noisy": 4, "r2d2": 1},
            summarize_pretrain=True,
        ),
    )
}
EXPERIMENTS = tuple(FIGURES)

#: The level the summaries time ("episodes and env steps to reach a 10-episode average of +10").
TARGET_REWARD = 10.0
TARGET_WINDOW = 10
#: Greedy games per evaluation of a model in fig7's forgetting table (at least 10).
FORGETTING_GAMES = 10
#: Fine-tuning games averaged as "the first games" on the new medium (the paper's figure 7: every
#: model "consistently missing the ball in the first few episodes").
FIRST_GAMES = 3


@dataclass(frozen=True)
class Budget:
    """How long each run of an experiment trains.

    ``env_steps``: the budget of a run (all games, all actors). ``finetune_env_steps``: fig7's
    fine-tuning runs. ``episodes``: with the paper budget, a run is extended (resumed with more
    env steps) until it has played this many episodes; ``finetune_episodes`` likewise for fig7.
    ``overrides``: TrainConfig settings every run of the budget uses. ``obs``: the observation
    type the budget is sized for, the experiment's default with it (None: any, state by default).
    """

    name: str
    env_steps: int
    finetune_env_steps: int
    describe: str
    episodes: dict[str, int] = field(default_factory=dict)
    finetune_episodes: int | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    obs: str | None = None  # the observations it is sized for (None: either)

    def episodes_for(self, figure: str) -> int | None:
        return self.episodes.get(figure)


# Settings every experiment run uses whatever the budget: no exporter (runs follow one another
# and tests run beside each other), a log line instead of a progress bar, a greedy evaluation
# only at the end.
RUN_DEFAULTS: dict[str, Any] = {"metrics_port": 0, "progress": False, "eval_interval": 0}

BUDGETS: dict[str, Budget] = {
    b.name: b
    for b in (
        Budget(
            "smoke",
            env_steps=1_500,
            finetune_env_steps=1_000,
            describe="1,500 env steps a run (fine-tuning 1,000), games to 2 points, 2 games an actor: "
            "seconds a run, for tests",
            overrides={
                "points_to_win": 2,
                "envs": 2,
                "learning_starts": 300,
                "replay_capacity": 5_000,
                "checkpoint_interval": 500,
                "eval_episodes": 2,
                "weight_sync_interval": 100,
                "actor_batch": 20,
            },
        ),
        Budget(
            "short",
            env_steps=150_000,
            finetune_env_steps=50_000,
            describe="150,000 env steps a run (fig7: fine-tuning 50,000 after fig4's runs; scaling: "
            "150,000 per actor count); sized for a figure of 4 algorithms x 3 seeds in under 30 "
            "minutes on 2 quiet cores with --obs state at 16 samples per insert (measured: figures "
            "fig4-6 took 13-14 minutes, fig7 5 after fig4; 1,150-1,720 env steps/s a sequential run, "
            "two at a time, and 1,580-2,220 a two-actor run)",
            overrides={"checkpoint_interval": 25_000, "eval_episodes": 10},
        ),
        Budget(
            "pixels",
            env_steps=60_000,
            finetune_env_steps=30_000,
            describe="60,000 env steps a run on pixels (fig7: fine-tuning 30,000) at 4 samples per "
            "insert and batch 32, a greedy evaluation of 3 games every 20,000 env steps; sized for "
            "a figure of 4 algorithms x 2 seeds in about an hour on 2 cores (a pixel update takes "
            "about 20 ms at batch 32 on two threads, so a ratio of 16 would hold a run to some 25 "
            "env steps/s; at 4 a two-actor noisy-net run beat the opponent within 50,000 env steps)",
            overrides={
                "samples_per_insert": 4.0,
                "batch_size": 32,
                "eval_interval": 20_000,
                "eval_episodes": 3,
                "checkpoint_interval": 20_000,
            },
            obs="pixels",
        ),
        Budget(
            "paper",
            env_steps=200_000,
            finetune_env_steps=50_000,
            describe="the paper's episode counts: fig4 and fig5 1,000 episodes, fig6 2,000, fig7 "
            "fine-tuning 100 after 1,000 on the baseline, scaling 300; a run starts with 200,000 "
            "env steps and is extended until it has played them (some million env steps a run)",
            episodes={"fig4": 1_000, "fig5": 1_000, "fig6": 2_000, "fig7": 1_000, "scaling": 300},
            finetune_episodes=100,
            overrides={"checkpoint_interval": 50_000, "eval_episodes": 10},
        ),
    )
}
BUDGET_NAMES = tuple(BUDGETS)


def budgets_help() -> str:
    return "; ".join(f"{b.name}: {b.describe}" for b in BUDGETS.values())
