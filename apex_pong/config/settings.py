"""Every training setting as one typed dataclass, read from TOML and overridden from the CLI.

`TrainConfig` is the single source of the settings: `apex-pong train --help` is generated from
the field docstrings below (the `help` metadata), a run directory's `config.toml` is its
`to_dict()`, and `--config FILE.toml` plus CLI flags are merged by `resolve_config`. Unknown
keys are errors. Values that do not come from the paper say where they come from.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field, fields
from typing import Any

from apex_pong.envs.params import DEFAULTS as ENV_DEFAULTS

# The env knobs below start from the env's own defaults (one source of the values).
_ENV_DEFAULTS = ENV_DEFAULTS


def _f(default: Any, help: str, group: str, **kw: Any) -> Any:
    """A dataclass field carrying its `--help` text and its group for the docs."""
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda: list(default), metadata={"help": help, "group": group, **kw})
    return field(default=default, metadata={"help": help, "group": group, **kw})


@dataclass
class TrainConfig:
    """Settings of one training run (sequential with ``num_actors=0``, Ape-X otherwise).

    Groups: algorithm, learning rule, exploration, replay, env, distributed, run.
    Units are in the help texts: "env steps" count agent steps summed over all games.
    """

    # --- algorithm
    algo: str = _f(
        "dqn",
        "dqn (epsilon-greedy), noisy (noisy-net, greedy on the noisy net) or r2d2 (recurrent: an LSTM "
        "over replayed sequences, epsilon-greedy or --noisy)",
        "algorithm",
    )
    dueling: bool = _f(True, "dueling Q head (Ape-X uses one)", "algorithm")
    hidden: list = _f([256, 256], "MLP hidden sizes for state observations", "algorithm")
    noisy_sigma0: float = _f(0.5, "NoisyLinear sigma_0 (Fortunato et al. 2017)", "algorithm")
    # --- R2D2 (Kapturowski et al. 2019; algo r2d2 only): the sequences and the LSTM.
    noisy: bool = _f(
        False,
        "r2d2 only: noisy layers, greedy on the noisy net (DQN's noisy net is --algo noisy)",
        "algorithm",
    )
    lstm_size: int = _f(0, "r2d2: LSTM units (0: 64 for state observations, 512 for pixels)", "algorithm")
    # 10 + 20 steps a sequence every 10 (a quarter of R2D2's Atari 40 + 80 every 40) and batches
    # of 16 sequences: measured on state, seed 0, with an LSTM of 64 (docs/reference.md, "R2D2").
    burn_in: int = _f(
        10, "r2d2: steps a sequence replays to rebuild the LSTM state before its unroll", "algorithm"
    )
    unroll: int = _f(20, "r2d2: steps of a sequence the loss trains on", "algorithm")
    period: int = _f(
        10, "r2d2: steps between the starts of a game's sequences (1..unroll; they overlap)", "algorithm"
    )
    sequence_batch: int = _f(16, "r2d2: sequences per learner batch (batch_size is DQN's)", "algorithm")
    priority_eta: float = _f(
        0.9, "r2d2: a sequence's priority, eta max|TD| + (1 - eta) mean|TD| (R2D2: 0.9)", "algorithm"
    )
    # --- learning rule
    n_step: int = _f(3, "n of n-step double Q-learning (Ape-X: 3)", "learning rule")
    double_q: bool = _f(True, "double Q-learning targets (false: plain DQN's max target)", "learning rule")
    gamma: float = _f(0.99, "discount per env step", "learning rule")
    # lr 1e-3 with a target copy every 100 updates (5e-4 and 1,000 before): README command 1 reaches
    # a greedy +15 after a median 5.5k updates instead of 8.6k-18.1k, figures 4-7 were re-run with
    # both (benchmarks/README.md, "A learning rate of 1e-3 with a target copy every 100 updates").
    lr: float = _f(1e-3, "Adam learning rate", "learning rule")
    adam_eps: float = _f(1.5e-4, "Adam epsilon (Rainbow's value)", "learning rule")
    batch_size: int = _f(64, "learner batch size in transitions (r2d2: sequence_batch)", "learning rule")
    grad_clip: float = _f(10.0, "gradient-norm clip (Ape-X: 40; 10 here, smaller nets)", "learning rule")
    target_update_interval: int = _f(100, "learner updates between target-network copies", "learning rule")
    # Measured (noisy, state, seed 0, 150k env steps; docs/internals.md "Replay ratio"): a 10-game
    # average of +10 at 73k env steps with 64, 114k with 16, not within 150k with 8; 16 costs a
    # quarter of 64's learner updates, so an Ape-X learner keeps up with 4x the actors' steps.
    samples_per_insert: float = _f(
        16.0,
        "replay ratio of both trainers: transitions the learner samples per inserted transition "
        "(sequential: batch_size/this env steps per update; Ape-X: the rate limiter, 0 turns it off; "
        "r2d2 counts a sampled sequence as unroll transitions, an inserted one as period)",
        "learning rule",
    )
    learning_starts: int = _f(
        2000, "transitions in replay before the first update (r2d2: sequences x period)", "learning rule"
    )
    # --- exploration (DQN only)
    epsilon_schedule: str = _f(
        "exp", "exp: the paper's eps0*exp(-t/k); linear: eps0 -> floor over k", "exploration"
    )
    epsilon0: float = _f(1.0, "initial epsilon (paper: 1.0)", "exploration")
    epsilon_decay_steps: float = _f(
        50_000.0,
        "k of eps0*exp(-t/k), in env steps; the paper's 'k=1000k' is ambiguous, see docs",
        "exploration",
    )
    epsilon_floor: float = _f(0.01, "lowest epsilon of the sequential schedule", "exploration")
    apex_epsilon_base: float = _f(0.4, "Ape-X per-actor eps_i = base^(1 + alpha*i/(N-1))", "exploration")
    apex_epsilon_alpha: float = _f(7.0, "alpha of the Ape-X per-actor epsilons", "exploration")
    # --- replay
    replay_capacity: int = _f(
        100_000,
        "replay capacity in transitions (paper: 100,000); r2d2: in steps played, held as "
        "replay_capacity/period sequences",
        "replay",
    )
    prioritized: bool = _f(True, "prioritized replay (False: uniform)", "replay")
    priority_alpha: float = _f(0.6, "priority exponent alpha (Ape-X: 0.6)", "replay")
    priority_beta0: float = _f(
        0.4, "initial importance-sampling exponent, annealed to 1 (Ape-X: 0.4)", "replay"
    )
    priority_eps: float = _f(1e-6, "added to |TD| before the exponent", "replay")
    # --- env (written as the [env] table; files with the older [environment] table still load)
    obs: str = _f(
        "state",
        "observation type: state (positions and velocities), state-positions (positions only, "
        "--frame-stack frames of them) or pixels",
        "env",
    )
    env_preset: str = _f("baseline", "baseline, half-speed, double-speed or changing", "env")
    refraction_speed: float | None = _f(None, "override the preset's layer speed ratio (> 0)", "env")
    envs: int = _f(8, "games per actor (vector env size K)", "env")
    frame_stack: int = _f(
        4, "frames per pixels or state-positions observation, oldest first (state has none)", "env"
    )
    points_to_win: int = _f(20, "an episode ends when either side reaches it (paper: 20)", "env")
    max_episode_steps: int = _f(20_000, "truncation, in env steps of one game", "env")
    medium_sigma: float = _f(
        _ENV_DEFAULTS["medium_sigma"], "std of the random walk's step (changing preset), in [0, 1]", "env"
    )
    layer: list = _f(
        list(_ENV_DEFAULTS["layer"]), "the layer's extent x0,x1 as fractions of the field's width", "env"
    )
    opponent_speed: float = _f(
        _ENV_DEFAULTS["opponent_speed"], "the scripted opponent's paddle speed per step, in (0, 1]", "env"
    )
    opponent_noise: float = _f(
        _ENV_DEFAULTS["opponent_noise"], "std of the opponent's aim in paddle reaches, in [0, 10]", "env"
    )
    # --- distributed (num_actors >= 1)
    num_actors: int = _f(0, "0: sequential, no Ray; N >= 1: Ape-X with N Ray actors", "distributed")
    replay_shards: int = _f(1, "replay actors (shards) beside the learner", "distributed")
    sample_batches: int = _f(
        8,
        "learner batches one sample request asks a shard for (1-16): k batches per Ray call, "
        "learned one after another, their priorities sent back together with the next request "
        "(8 with weights_publish_interval 50: two-actor state runs 1.2-1.4x faster than 4 with 20, "
        "benchmarks/README.md)",
        "distributed",
    )
    samples_per_insert_tolerance: float = _f(
        0.5, "rate limiter error buffer, as a fraction of samples_per_insert x min size", "distributed"
    )
    actor_batch: int = _f(
        50,
        "n-step transitions (r2d2: sequences) an actor batches before one replay call (Ape-X: 50)",
        "distributed",
    )
    actor_ray_budget: float = _f(
        0.05,
        "actors grow their batches (up to 8x actor_batch) while Ray calls take more than this share "
        "of their time (0: fixed batches)",
        "distributed",
    )
    weight_sync_interval: int = _f(400, "actor env steps between weight pulls (Ape-X: 400)", "distributed")
    ray_address: str | None = _f(
        None, "join this Ray cluster instead of starting one on 127.0.0.1", "distributed"
    )
    actor_cpus: float = _f(
        0.0,
        "CPU resource each Ray actor reserves, may be fractional (0: min(1, free CPUs / num_actors))",
        "distributed",
    )
    weights_publish_interval: int = _f(
        50,
        "fewest learner updates between weight publications (ray.put once per version, made when "
        "an actor pulls and the published weights are this many updates old; actors pull every "
        "weight_sync_interval env steps)",
        "distributed",
    )
    actor_nice: int = _f(
        0,
        "OS niceness added to actor processes, so the learner and replay win a busy CPU (0..19)",
        "distributed",
    )
    medium_sync: str = _f(
        "none",
        "none: each game has its own medium; shared: one medium for the whole run, one clock "
        "(run env steps / games), seen by every game of every actor (random_walk or schedule)",
        "distributed",
    )
    pin_cpus: str = _f(
        "auto",
        "local Ray: auto gives the learner CPUs of its own and actors/shards the rest (Linux); off",
        "distributed",
    )
    # --- run
    env_steps: int = _f(200_000, "training budget in env steps (all games, all actors)", "run")
    seed: int = _f(0, "seed of envs, networks and replay", "run")
    run_dir: str | None = _f(None, "run directory (default runs/<preset>__<algo>__<seed>__<time>)", "run")
    device: str = _f("auto", "auto, cpu or cuda (learner)", "run")
    init_from: str | None = _f(
        None,
        "fine-tune: start from the online and target weights of this run directory or checkpoint "
        "(same obs, algo and network); DQN exploration starts from this run's own epsilon0 "
        "schedule (new medium, new data)",
        "run",
    )
    redis_url: str | None = _f(
        None, "keep the run's newest weights and episode stream in this Redis (redis://HOST:PORT/DB)", "run"
    )
    precision: str = _f("fp32", "fp32 or bf16 (autocast; channels-last CNN)", "run")
    compile_learner: bool = _f(
        False, "torch.compile the learner's networks (autograd path: CNN, bf16); see benchmarks", "run"
    )
    torch_threads: int = _f(
        0, "torch threads of the learner (0: auto, 1 for state observations, all cores for pixels)", "run"
    )
    eval_interval: int = _f(50_000, "env steps between greedy evaluations (0: only at the end)", "run")
    eval_episodes: int = _f(5, "games per greedy evaluation", "run")
    checkpoint_interval: int = _f(50_000, "env steps between checkpoints", "run")
    checkpoint_replay: bool = _f(
        False,
        "write the replay buffer beside every checkpoint (replay.npz; replay-S.npz per Ape-X shard, which "
        "a restarted shard also starts from) and start a resumed run from it",
        "run",
    )
    log_interval: int = _f(
        5_000, "env steps between rows of metrics.csv and TensorBoard scalars in the run directory", "run"
    )
    metrics_port: int = _f(8000, "Prometheus exporter port (0: off)", "run")
    metrics_host: str = _f("127.0.0.1", "Prometheus exporter address", "run")
    progress: bool = _f(True, "progress bar on a terminal (a log line otherwise)", "run")

    # ------------------------------------------------------------------ helpers
    @property
    def noisy_net(self) -> bool:
        """True when the network has noisy layers: ``algo = "noisy"``, or r2d2 with ``noisy``."""
        return self.algo == "noisy" or (self.algo == "r2d2" and bool(self.noisy))

    @property
    def recurrent(self) -> bool:
        """True for the recurrent agent (``algo = "r2d2"``)."""
        return self.algo == "r2d2"

    def replay_slots(self) -> int:
        """The replay's capacity in its own items: transitions, or for r2d2 sequences, one per
        ``period`` steps of ``replay_capacity`` (so ``replay_capacity`` counts steps played)."""
        if self.recurrent:
            return max(1, math.ceil(self.replay_capacity / self.period))
        return self.replay_capacity

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (TOML- and msgpack-able); None values are left out."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def to_saved_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` as a run saves it (config.toml, the checkpoint, the Redis record): the
        ``redis_url`` without its password, which comes from REDIS_PASSWORD when the run resumes."""
        values = self.to_dict()
        if values.get("redis_url"):
            from apex_pong.config.urls import strip_password

            values["redis_url"] = strip_password(values["redis_url"])
        return values

    def validate(self) -> TrainConfig:
        """Raise ValueError naming the first bad value and its allowed range."""
        from apex_pong.config.checks import validate_settings

        validate_settings(self)
        return self

    def env_kwargs(self, preset: str | None = None) -> dict[str, Any]:
        """Keyword arguments of `RefractivePongEnv` for this run (or for another preset)."""
        from apex_pong.envs import make_env_kwargs

        overrides: dict[str, Any] = {
            "obs_type": self.obs,
            "frame_stack": self.frame_stack,
            "points_to_win": self.points_to_win,
            "max_episode_steps": self.max_episode_steps,
            "medium_sigma": self.medium_sigma,
            "layer": tuple(self.layer),
            "opponent_speed": self.opponent_speed,
            "opponent_noise": self.opponent_noise,
        }
        if self.refraction_speed is not None and preset is None:
            overrides["refraction_speed"] = self.refraction_speed
        return make_env_kwargs(preset or self.env_preset, **overrides)


FIELD_NAMES = tuple(f.name for f in fields(TrainConfig))


_SAME = "its name in Stable-Baselines3 and CleanRL"
#: Other libraries' names of our settings (Stable-Baselines3's DQN, CleanRL's dqn.py, RLlib's
#: DQN), each with our name and, where the two differ in more than the name, how.
OTHER_NAMES: dict[str, tuple[str, str]] = {
    "learning_rate": ("lr", _SAME),
    "buffer_size": ("replay_capacity", _SAME + ", in transitions"),
    "total_timesteps": ("env_steps", _SAME + ": env steps of all games and actors"),
    "num_envs": ("envs", "CleanRL's name: games per actor"),
    "n_envs": ("envs", "Stable-Baselines3's name: games per actor"),
    "train_freq": ("samples_per_insert", "the replay ratio here: batch_size / train_freq"),
    "train_frequency": ("samples_per_insert", "the replay ratio here: batch_size / train_frequency"),
    "gradient_steps": (
        "samples_per_insert",
        "the replay ratio here: gradient_steps x batch_size / train_freq",
    ),
    "tau": ("target_update_interval", "here the target network is copied whole every N learner updates"),
    "target_network_frequency": ("target_update_interval", "CleanRL's name; here in learner updates"),
    "target_network_update_freq": ("target_update_interval", "RLlib's name; here in learner updates"),
    "exploration_fraction": ("epsilon_decay_steps", "here in env steps, not a fraction of the budget"),
    "exploration_initial_eps": ("epsilon0", "Stable-Baselines3's name"),
    "exploration_final_eps": ("epsilon_floor", "Stable-Baselines3's name"),
    "start_e": ("epsilon0", "CleanRL's name"),
    "end_e": ("epsilon_floor", "CleanRL's name"),
    "max_grad_norm": ("grad_clip", "Stable-Baselines3's name"),
    "net_arch": ("hidden", "Stable-Baselines3's name: the MLP's hidden sizes"),
    "hiddens": ("hidden", "RLlib's name: the MLP's hidden sizes"),
    "adam_epsilon": ("adam_eps", "RLlib's name"),
    "prioritized_replay_alpha": ("priority_alpha", "RLlib's name"),
    "prioritized_replay_beta": ("priority_beta0", "RLlib's name: the initial exponent, annealed to 1"),
    "prioritized_replay_eps": ("priority_eps", "RLlib's name"),
    "sigma0": ("noisy_sigma0", "RLlib's name"),
    "num_workers": ("num_actors", "RLlib's name: Ape-X actors"),
    "num_env_runners": ("num_actors", "RLlib's name: Ape-X actors"),
    "num_steps_sampled_before_learning_starts": ("learning_starts", "RLlib's name"),
    "env_id": ("env_preset", "CleanRL's name: here one of the refractive Pong's media"),
    "cuda": ("device", 'CleanRL\'s switch: here device = "cuda"'),
}


def unknown_setting_message(key: str) -> str:
    """``unknown setting 'lr_rate'; did you mean `lr`?`` (the closest name, difflib), one line.

    A setting as Stable-Baselines3, CleanRL or RLlib name it is pointed to ours
    (:data:`OTHER_NAMES`): ``unknown setting 'learning_rate'; did you mean `lr`? (its name in
    Stable-Baselines3 and CleanRL)``."""
    text = str(key).strip().lower().replace("-", "_")
    if text in OTHER_NAMES:
        ours, how = OTHER_NAMES[text]
        return f"unknown setting {str(key)!r}; did you mean `{ours}`? ({how})"
    close = difflib.get_close_matches(text, FIELD_NAMES, n=1, cutoff=0.6)
    if not close:  # a known name as one word of it: lr_rate -> lr
        close = [name for name in FIELD_NAMES if name in text.split("_")][:1]
    hint = f"did you mean `{close[0]}`?" if close else "see `apex-pong train --help` for the settings"
    return f"unknown setting {str(key)!r}; {hint}"
