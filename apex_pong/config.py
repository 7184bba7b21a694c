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
from pathlib import Path
from typing import Any

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser as the `tomli` package (a dependency there)
    import tomli as tomllib

from apex_pong.envs.params import DEFAULTS as ENV_DEFAULTS

ALGOS = ("dqn", "noisy")
OBS_TYPES = ("state", "pixels")
EPSILON_SCHEDULES = ("exp", "linear")
DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("fp32", "bf16")
PIN_MODES = ("auto", "off")  # apex_pong.apex.placement
MEDIUM_SYNC = ("none", "shared")  # apex_pong.apex.shared_medium
#: Older names of TOML tables, still read (settings are flat keys; tables only group them).
LEGACY_GROUPS = {"environment": "env"}
#: Tables of a run's config.toml that record facts, not settings (never read back as settings):
#: ``init_from_source`` says where fine-tuned weights came from (apex_pong.run.init_from).
RECORD_TABLES = ("init_from_source", "identity")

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
    algo: str = _f("dqn", "dqn (epsilon-greedy) or noisy (noisy-net, greedy on the noisy net)", "algorithm")
    dueling: bool = _f(True, "dueling Q head (Ape-X uses one)", "algorithm")
    hidden: list = _f([256, 256], "MLP hidden sizes for state observations", "algorithm")
    noisy_sigma0: float = _f(0.5, "NoisyLinear sigma_0 (Fortunato et al. 2017)", "algorithm")
    # --- learning rule
    n_step: int = _f(3, "n of n-step double Q-learning (Ape-X: 3)", "learning rule")
    double_q: bool = _f(True, "double Q-learning targets (false: plain DQN's max target)", "learning rule")
    gamma: float = _f(0.99, "discount per env step", "learning rule")
    # lr 1e-3 with a target copy every 100 updates (5e-4 and 1,000 before): README command 1 reaches
    # a greedy +15 after a median 5.5k updates instead of 8.6k-18.1k, figures 4-7 were re-run with
    # both (benchmarks/README.md, "A learning rate of 1e-3 with a target copy every 100 updates").
    lr: float = _f(1e-3, "Adam learning rate", "learning rule")
    adam_eps: float = _f(1.5e-4, "Adam epsilon (Rainbow's value)", "learning rule")
    batch_size: int = _f(64, "learner batch size (transitions)", "learning rule")
    grad_clip: float = _f(10.0, "gradient-norm clip (Ape-X: 40; 10 here, smaller nets)", "learning rule")
    target_update_interval: int = _f(100, "learner updates between target-network copies", "learning rule")
    # Measured (noisy, state, seed 0, 150k env steps; docs/internals.md "Replay ratio"): a 10-game
    # average of +10 at 73k env steps with 64, 114k with 16, not within 150k with 8; 16 costs a
    # quarter of 64's learner updates, so an Ape-X learner keeps up with 4x the actors' steps.
    samples_per_insert: float = _f(
        16.0,
        "replay ratio of both trainers: transitions the learner samples per inserted transition "
        "(sequential: batch_size/this env steps per update; Ape-X: the rate limiter, 0 turns it off)",
        "learning rule",
    )
    learning_starts: int = _f(2000, "transitions in replay before the first update", "learning rule")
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
    replay_capacity: int = _f(100_000, "replay capacity in transitions (paper: 100,000)", "replay")
    prioritized: bool = _f(True, "prioritized replay (False: uniform)", "replay")
    priority_alpha: float = _f(0.6, "priority exponent alpha (Ape-X: 0.6)", "replay")
    priority_beta0: float = _f(
        0.4, "initial importance-sampling exponent, annealed to 1 (Ape-X: 0.4)", "replay"
    )
    priority_eps: float = _f(1e-6, "added to |TD| before the exponent", "replay")
    # --- env (written as the [env] table; files with the older [environment] table still load)
    obs: str = _f("state", "observation type: state or pixels", "env")
    env_preset: str = _f("baseline", "baseline, half-speed, double-speed or changing", "env")
    refraction_speed: float | None = _f(None, "override the preset's layer speed ratio (> 0)", "env")
    envs: int = _f(8, "games per actor (vector env size K)", "env")
    frame_stack: int = _f(4, "frames per pixel observation", "env")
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
        50, "n-step transitions an actor batches before one replay call (Ape-X: 50)", "distributed"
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
    def to_dict(self) -> dict[str, Any]:
        """Plain dict (TOML- and msgpack-able); None values are left out."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def to_saved_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` as a run saves it (config.toml, the checkpoint, the Redis record): the
        ``redis_url`` without its password, which comes from REDIS_PASSWORD when the run resumes."""
        values = self.to_dict()
        if values.get("redis_url"):
            from apex_pong.store.redis_store import strip_password

            values["redis_url"] = strip_password(values["redis_url"])
        return values

    def validate(self) -> TrainConfig:
        """Raise ValueError naming the first bad value and its allowed range."""
        _choice("algo", self.algo, ALGOS)
        _choice("obs", self.obs, OBS_TYPES)
        _choice("epsilon_schedule", self.epsilon_schedule, EPSILON_SCHEDULES)
        _choice("device", self.device, DEVICES)
        _choice("precision", self.precision, PRECISIONS)
        _choice("pin_cpus", self.pin_cpus, PIN_MODES)
        _choice("medium_sync", self.medium_sync, MEDIUM_SYNC)
        from apex_pong.envs import ENV_PRESETS

        _choice("env_preset", self.env_preset, tuple(ENV_PRESETS))
        _int_at_least("n_step", self.n_step, 1)
        _int_at_least("batch_size", self.batch_size, 1)
        _int_at_least("target_update_interval", self.target_update_interval, 1)
        _int_at_least("learning_starts", self.learning_starts, 0)
        _int_at_least("replay_capacity", self.replay_capacity, 1)
        _int_at_least("envs", self.envs, 1)
        _int_at_least("frame_stack", self.frame_stack, 1)
        _int_at_least("points_to_win", self.points_to_win, 1)
        _int_at_least("max_episode_steps", self.max_episode_steps, 1)
        _int_at_least("num_actors", self.num_actors, 0)
        _int_at_least("replay_shards", self.replay_shards, 1)
        _int_at_least("sample_batches", self.sample_batches, 1)
        _in_range("sample_batches", self.sample_batches, 1, 16)
        _int_at_least("actor_batch", self.actor_batch, 1)
        _int_at_least("weight_sync_interval", self.weight_sync_interval, 1)
        _int_at_least("weights_publish_interval", self.weights_publish_interval, 1)
        _int_at_least("actor_nice", self.actor_nice, 0)
        if self.actor_nice > 19:
            raise ValueError(f"actor_nice={self.actor_nice!r} is out of range; allowed: an integer in 0..19")
        _int_at_least("env_steps", self.env_steps, 1)
        _int_at_least("eval_interval", self.eval_interval, 0)
        _int_at_least("eval_episodes", self.eval_episodes, 0)
        _int_at_least("checkpoint_interval", self.checkpoint_interval, 1)
        _int_at_least("log_interval", self.log_interval, 1)
        _int_at_least("torch_threads", self.torch_threads, 0)
        _int_at_least("seed", self.seed, 0)
        if not isinstance(self.metrics_port, int) or not 0 <= self.metrics_port <= 65535:
            raise ValueError(f"metrics_port={self.metrics_port!r} is out of range; allowed: 0..65535")
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ValueError(f"hidden={self.hidden!r} is invalid; allowed: a non-empty list of ints >= 1")
        _in_range("gamma", self.gamma, 0.0, 1.0)
        _in_range("epsilon0", self.epsilon0, 0.0, 1.0)
        _in_range("epsilon_floor", self.epsilon_floor, 0.0, 1.0)
        # The actors' rule (apex_pong.agents.exploration.apex_epsilons): 0 < base < 1.
        _in_open_range("apex_epsilon_base", self.apex_epsilon_base, 0.0, 1.0)
        _in_range("priority_beta0", self.priority_beta0, 0.0, 1.0)
        _positive("lr", self.lr)
        _positive("adam_eps", self.adam_eps)
        _positive("grad_clip", self.grad_clip)
        _positive("epsilon_decay_steps", self.epsilon_decay_steps)
        _positive("noisy_sigma0", self.noisy_sigma0)
        _positive("priority_eps", self.priority_eps)
        _at_least("priority_alpha", self.priority_alpha, 0.0)
        _at_least("apex_epsilon_alpha", self.apex_epsilon_alpha, 0.0)
        _at_least("samples_per_insert", self.samples_per_insert, 0.0)
        if self.num_actors == 0 and not self.samples_per_insert > 0:
            raise ValueError(
                f"samples_per_insert={self.samples_per_insert!r} is out of range for num_actors=0; "
                "allowed: a number > 0 (0 turns off only the Ape-X rate limiter)"
            )
        _at_least("samples_per_insert_tolerance", self.samples_per_insert_tolerance, 0.0)
        _at_least("actor_cpus", self.actor_cpus, 0.0)
        _in_range("actor_ray_budget", self.actor_ray_budget, 0.0, 1.0)
        if self.redis_url is not None:
            from apex_pong.store.redis_store import check_redis_url

            check_redis_url(self.redis_url)
        if self.refraction_speed is not None:
            _positive("refraction_speed", self.refraction_speed)
        if not isinstance(self.layer, (list, tuple)) or len(self.layer) != 2:
            raise ValueError(f"layer={self.layer!r} is not a pair x0,x1; allowed: 0 <= x0 < x1 <= 1")
        self.env_kwargs()  # the env's own checks (medium_sigma, layer, opponent_*): one place
        from apex_pong.apex.shared_medium import check_medium_sync

        check_medium_sync(self)
        if self.init_from is not None and (not isinstance(self.init_from, str) or not self.init_from):
            raise ValueError(
                f"init_from={self.init_from!r} is invalid; allowed: a run directory or checkpoint"
            )
        _replay_fits(self)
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


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not allowed; allowed: {', '.join(allowed)}")


def _int_at_least(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name}={value!r} is out of range; allowed: an integer >= {low}")


def _in_range(name: str, value: Any, low: float, high: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not low <= value <= high:
        raise ValueError(f"{name}={value!r} is out of range; allowed: [{low}, {high}]")


def _in_open_range(name: str, value: Any, low: float, high: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not low < value < high:
        raise ValueError(f"{name}={value!r} is out of range; allowed: ({low}, {high}), both ends excluded")


def _positive(name: str, value: Any) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} is out of range; allowed: a number > 0")


def _at_least(name: str, value: Any, low: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
        raise ValueError(f"{name}={value!r} is out of range; allowed: a number >= {low}")


def _replay_fits(cfg: TrainConfig) -> None:
    """A replay that can never hold a batch (or ``learning_starts`` transitions) never learns."""
    need = max(cfg.batch_size, cfg.learning_starts)
    if cfg.replay_capacity < need:
        raise ValueError(
            f"replay_capacity={cfg.replay_capacity!r} is out of range; allowed: an integer >= {need} "
            f"(batch_size={cfg.batch_size}, learning_starts={cfg.learning_starts}: "
            "learning would never start)"
        )
    per_shard = math.ceil(cfg.replay_capacity / max(1, cfg.replay_shards))
    if cfg.num_actors >= 1 and per_shard < cfg.batch_size:
        raise ValueError(
            f"replay_capacity={cfg.replay_capacity!r} is out of range; allowed: an integer >= "
            f"{cfg.batch_size * cfg.replay_shards} (each of the {cfg.replay_shards} replay shards "
            f"must hold batch_size={cfg.batch_size} transitions)"
        )


FIELD_NAMES = tuple(f.name for f in fields(TrainConfig))


def unknown_setting_message(key: str) -> str:
    """``unknown setting 'lr_rate'; did you mean `lr`?`` (the closest name, difflib), one line."""
    text = str(key).strip().lower().replace("-", "_")
    close = difflib.get_close_matches(text, FIELD_NAMES, n=1, cutoff=0.6)
    if not close:  # a known name as one word of it: lr_rate -> lr
        close = [name for name in FIELD_NAMES if name in text.split("_")][:1]
    hint = f"did you mean `{close[0]}`?" if close else "see `apex-pong train --help` for the settings"
    return f"unknown setting {str(key)!r}; {hint}"


def config_from_dict(values: dict[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """Overlay `values` on `base` (defaults when None); unknown keys and wrong types raise ValueError."""
    values = _legacy(values)
    unknown = sorted(set(values) - set(FIELD_NAMES), key=str)
    if unknown:
        raise ValueError(unknown_setting_message(unknown[0]))
    cfg = dataclasses.replace(base or TrainConfig(), **_coerce(values))
    return cfg


def _legacy(values: dict[str, Any]) -> dict[str, Any]:
    """Settings of older runs: ``train_freq`` (env steps per update of the sequential trainer)
    became ``samples_per_insert`` = batch_size / train_freq; Ape-X runs never used it."""
    if "train_freq" not in values:
        return values
    out = dict(values)
    train_freq = out.pop("train_freq")
    if int(out.get("num_actors", 0)) == 0 and isinstance(train_freq, (int, float)) and train_freq > 0:
        out["samples_per_insert"] = float(out.get("batch_size", TrainConfig.batch_size)) / float(train_freq)
    return out


# What a field's declared type accepts from TOML or Python (ints where floats are expected).
_TYPE_CHECKS: dict[str, tuple[str, Any]] = {
    "bool": ("true or false", lambda v: isinstance(v, bool)),
    "int": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "float": ("a number", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)),
    "str": ("a string", lambda v: isinstance(v, str)),
    "list": ("a list", lambda v: isinstance(v, list)),
}


def _coerce(values: dict[str, Any]) -> dict[str, Any]:
    """Check each value against its field's type; ints become floats where floats are expected."""
    out = dict(values)
    types = {f.name: str(f.type) for f in fields(TrainConfig)}
    for key, value in values.items():
        declared = types[key]
        optional = declared.endswith(" | None")
        base = declared.removesuffix(" | None")
        if value is None and optional:
            continue
        check = _TYPE_CHECKS.get(base)
        if check is not None and not check[1](value):
            allowed = check[0] + (" (or unset)" if optional else "")
            raise ValueError(f"{key}={value!r} has the wrong type; allowed: {allowed}")
        if base == "float" and isinstance(value, int):
            out[key] = float(value)
    return out


# Section names of an older layout still read, old name -> current group (e.g. a renamed group).
SECTION_ALIASES: dict[str, str] = LEGACY_GROUPS


def known_sections() -> frozenset[str]:
    """TOML section names a settings file may use: the field groups (from the field metadata),
    with spaces or underscores, plus :data:`SECTION_ALIASES`."""
    groups = {str(f.metadata["group"]) for f in fields(TrainConfig)}
    names = groups | {g.replace(" ", "_") for g in groups} | set(SECTION_ALIASES) | set(LEGACY_GROUPS)
    return frozenset(names)


def _read_toml_file(path: Path) -> dict[str, Any]:
    """The TOML of a settings file; ValueError (one line) for a missing one, a folder, a device,
    a FIFO (refused before it is opened: opening one blocks), more than 1 MiB, text that is not
    UTF-8, a file the OS will not read, or invalid TOML (apex_pong.run.inputs)."""
    from apex_pong.run.inputs import read_small_text

    text = read_small_text(path, "config file")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {str(path)!r} is not valid TOML: {exc}") from None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a settings file: flat keys, or keys under any [group] tables (merged)."""
    path = Path(path)
    data = _read_toml_file(path)
    flat: dict[str, Any] = {}
    sections = known_sections()
    for key, value in data.items():
        if key in RECORD_TABLES:
            continue
        if isinstance(value, dict) and key not in FIELD_NAMES:
            if key not in sections:
                close = difflib.get_close_matches(key, sorted(sections), n=1, cutoff=0.6)
                hint = f"did you mean [{close[0]}]?" if close else "allowed: " + ", ".join(
                    sorted(s for s in sections if " " not in s)
                )
                raise ValueError(f"config file {str(path)!r}: unknown section [{key}]; {hint}")
            for name, inner in value.items():
                if isinstance(inner, dict):
                    raise ValueError(
                        f"config file {str(path)!r}: [{key}.{name}] is a table; allowed: settings "
                        "directly under a group section"
                    )
                if name in flat:
                    raise ValueError(f"config file {str(path)!r}: setting {name!r} is given twice")
                flat[name] = inner
        else:
            if key in flat:
                raise ValueError(f"config file {str(path)!r}: setting {key!r} is given twice")
            flat[key] = value
    return flat


def resolve_config(file: str | Path | None, overrides: dict[str, Any]) -> TrainConfig:
    """Defaults < settings file < CLI overrides; validated."""
    cfg = TrainConfig()
    if file is not None:
        cfg = config_from_dict(load_toml(file), cfg)
    cfg = config_from_dict(overrides, cfg)
    return cfg.validate()


def load_records(path: str | Path) -> dict[str, dict[str, Any]]:
    """The record tables (``RECORD_TABLES``) of a run's config.toml ({} when it has none)."""
    path = Path(path)
    if not path.exists():
        return {}
    data = _read_toml_file(path)
    return {k: dict(v) for k, v in data.items() if k in RECORD_TABLES and isinstance(v, dict)}


def dump_toml(cfg: TrainConfig, records: dict[str, dict[str, Any]] | None = None) -> str:
    """The resolved settings as TOML text, grouped as in the dataclass; ``records`` (tables of
    ``RECORD_TABLES``) are written after them."""
    import tomli_w

    groups: dict[str, dict[str, Any]] = {}
    values = cfg.to_saved_dict()
    for f in fields(TrainConfig):
        if f.name in values:
            groups.setdefault(f.metadata["group"].replace(" ", "_"), {})[f.name] = values[f.name]
    for name, table in (records or {}).items():
        if name not in RECORD_TABLES:
            raise ValueError(f"record table {name!r} is not allowed; allowed: {', '.join(RECORD_TABLES)}")
        groups[name] = dict(table)
    return tomli_w.dumps(groups)
