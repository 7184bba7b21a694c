"""The value checks of the settings: each raises ValueError naming the value and its allowed range.

``cfg`` is a :class:`~apex_pong.config.settings.TrainConfig` (typed ``Any`` here: the settings
import these checks, and a check never needs the class itself)."""

from __future__ import annotations

import math
from typing import Any

from apex_pong.config.constants import (
    ALGOS,
    DEVICES,
    EPSILON_SCHEDULES,
    MEDIUM_SYNC,
    OBS_TYPES,
    PIN_MODES,
    PRECISIONS,
)
from apex_pong.config.urls import check_redis_url

__all__ = [
    "MAXIMA",
    "at_least",
    "at_most",
    "check_medium_sync",
    "check_r2d2",
    "choice",
    "in_open_range",
    "in_range",
    "int_at_least",
    "positive",
    "replay_fits",
    "validate_settings",
]


# Far past any use (every run this project measured sits 100x or more below each), and each of
# these would exhaust memory or time before a run could answer: ``samples_per_insert=1e308`` made
# the sequential trainer's learner loop run forever and ignore Ctrl-C; a batch, an eval or an
# n-step window of millions allocates gigabytes per step. Larger values are refused in one line.
MAXIMA: dict[str, float] = {
    "samples_per_insert": 4096.0,
    "batch_size": 65_536,
    "n_step": 1000,
    "envs": 4096,
    "frame_stack": 64,
    "eval_episodes": 10_000,
    "replay_shards": 256,
    "actor_batch": 1_000_000,
    "points_to_win": 1_000_000,
}
MAX_HIDDEN_LAYERS = 16
MAX_HIDDEN_WIDTH = 65_536


def validate_settings(cfg: Any) -> None:
    """Every setting's check (TrainConfig.validate); the first bad value is a ValueError."""
    from apex_pong.envs import ENV_PRESETS

    choice("algo", cfg.algo, ALGOS)
    choice("obs", cfg.obs, OBS_TYPES)
    choice("epsilon_schedule", cfg.epsilon_schedule, EPSILON_SCHEDULES)
    choice("device", cfg.device, DEVICES)
    choice("precision", cfg.precision, PRECISIONS)
    choice("pin_cpus", cfg.pin_cpus, PIN_MODES)
    choice("medium_sync", cfg.medium_sync, MEDIUM_SYNC)
    choice("env_preset", cfg.env_preset, tuple(ENV_PRESETS))
    for name, high in MAXIMA.items():  # after the types: each is a number here
        at_most(name, getattr(cfg, name), high)
    if len(cfg.hidden) > MAX_HIDDEN_LAYERS or any(
        h > MAX_HIDDEN_WIDTH for h in cfg.hidden if isinstance(h, int)
    ):
        raise ValueError(
            f"hidden={cfg.hidden!r} is out of range; allowed: at most {MAX_HIDDEN_LAYERS} layers of at "
            f"most {MAX_HIDDEN_WIDTH} units"
        )
    int_at_least("n_step", cfg.n_step, 1)
    int_at_least("batch_size", cfg.batch_size, 1)
    int_at_least("target_update_interval", cfg.target_update_interval, 1)
    int_at_least("learning_starts", cfg.learning_starts, 0)
    int_at_least("replay_capacity", cfg.replay_capacity, 1)
    int_at_least("envs", cfg.envs, 1)
    int_at_least("frame_stack", cfg.frame_stack, 1)
    int_at_least("points_to_win", cfg.points_to_win, 1)
    int_at_least("max_episode_steps", cfg.max_episode_steps, 1)
    int_at_least("num_actors", cfg.num_actors, 0)
    int_at_least("replay_shards", cfg.replay_shards, 1)
    int_at_least("sample_batches", cfg.sample_batches, 1)
    in_range("sample_batches", cfg.sample_batches, 1, 16)
    int_at_least("actor_batch", cfg.actor_batch, 1)
    int_at_least("weight_sync_interval", cfg.weight_sync_interval, 1)
    int_at_least("weights_publish_interval", cfg.weights_publish_interval, 1)
    int_at_least("actor_nice", cfg.actor_nice, 0)
    if cfg.actor_nice > 19:
        raise ValueError(f"actor_nice={cfg.actor_nice!r} is out of range; allowed: an integer in 0..19")
    int_at_least("env_steps", cfg.env_steps, 1)
    int_at_least("eval_interval", cfg.eval_interval, 0)
    int_at_least("eval_episodes", cfg.eval_episodes, 0)
    int_at_least("checkpoint_interval", cfg.checkpoint_interval, 1)
    int_at_least("log_interval", cfg.log_interval, 1)
    int_at_least("torch_threads", cfg.torch_threads, 0)
    int_at_least("seed", cfg.seed, 0)
    if not isinstance(cfg.metrics_port, int) or not 0 <= cfg.metrics_port <= 65535:
        raise ValueError(f"metrics_port={cfg.metrics_port!r} is out of range; allowed: 0..65535")
    if not cfg.hidden or any(not isinstance(h, int) or h < 1 for h in cfg.hidden):
        raise ValueError(f"hidden={cfg.hidden!r} is invalid; allowed: a non-empty list of ints >= 1")
    in_range("gamma", cfg.gamma, 0.0, 1.0)
    in_range("epsilon0", cfg.epsilon0, 0.0, 1.0)
    in_range("epsilon_floor", cfg.epsilon_floor, 0.0, 1.0)
    # The actors' rule (apex_pong.agents.exploration.apex_epsilons): 0 < base < 1.
    in_open_range("apex_epsilon_base", cfg.apex_epsilon_base, 0.0, 1.0)
    in_range("priority_beta0", cfg.priority_beta0, 0.0, 1.0)
    positive("lr", cfg.lr)
    positive("adam_eps", cfg.adam_eps)
    positive("grad_clip", cfg.grad_clip)
    positive("epsilon_decay_steps", cfg.epsilon_decay_steps)
    positive("noisy_sigma0", cfg.noisy_sigma0)
    positive("priority_eps", cfg.priority_eps)
    at_least("priority_alpha", cfg.priority_alpha, 0.0)
    at_least("apex_epsilon_alpha", cfg.apex_epsilon_alpha, 0.0)
    at_least("samples_per_insert", cfg.samples_per_insert, 0.0)
    if cfg.num_actors == 0 and not cfg.samples_per_insert > 0:
        raise ValueError(
            f"samples_per_insert={cfg.samples_per_insert!r} is out of range for num_actors=0; "
            "allowed: a number > 0 (0 turns off only the Ape-X rate limiter)"
        )
    at_least("samples_per_insert_tolerance", cfg.samples_per_insert_tolerance, 0.0)
    at_least("actor_cpus", cfg.actor_cpus, 0.0)
    in_range("actor_ray_budget", cfg.actor_ray_budget, 0.0, 1.0)
    if cfg.redis_url is not None:
        check_redis_url(cfg.redis_url)
    if cfg.refraction_speed is not None:
        positive("refraction_speed", cfg.refraction_speed)
    if not isinstance(cfg.layer, (list, tuple)) or len(cfg.layer) != 2:
        raise ValueError(f"layer={cfg.layer!r} is not a pair x0,x1; allowed: 0 <= x0 < x1 <= 1")
    cfg.env_kwargs()  # the env's own checks (medium_sigma, layer, opponent_*): one place
    check_medium_sync(cfg)
    if cfg.init_from is not None and (not isinstance(cfg.init_from, str) or not cfg.init_from):
        raise ValueError(f"init_from={cfg.init_from!r} is invalid; allowed: a run directory or checkpoint")
    check_r2d2(cfg)
    replay_fits(cfg)


#: The largest sequence settings (a sequence of burn_in + unroll steps is one replay item).
MAX_SEQUENCE = 10_000
MAX_LSTM = 65_536


def check_r2d2(cfg: Any) -> None:
    """The recurrent agent's settings (checked whatever the algo: a config file carries them all);
    ``noisy`` only with r2d2 (DQN's noisy net is ``algo = "noisy"``)."""
    int_at_least("burn_in", cfg.burn_in, 0)
    int_at_least("unroll", cfg.unroll, 1)
    int_at_least("period", cfg.period, 1)
    int_at_least("lstm_size", cfg.lstm_size, 0)
    int_at_least("sequence_batch", cfg.sequence_batch, 1)
    at_most("sequence_batch", cfg.sequence_batch, MAXIMA["batch_size"])
    for name in ("burn_in", "unroll"):
        at_most(name, getattr(cfg, name), MAX_SEQUENCE)
    at_most("lstm_size", cfg.lstm_size, MAX_LSTM)
    if cfg.period > cfg.unroll:
        raise ValueError(
            f"period={cfg.period!r} is out of range; allowed: an integer in 1..unroll={cfg.unroll} "
            "(a longer period leaves steps that no sequence trains on)"
        )
    in_range("priority_eta", cfg.priority_eta, 0.0, 1.0)
    if not isinstance(cfg.noisy, bool):
        raise ValueError(f"noisy={cfg.noisy!r} is invalid; allowed: true or false")
    if cfg.noisy and cfg.algo != "r2d2":
        raise ValueError(
            f"noisy=True is not allowed with algo={cfg.algo!r}; allowed: algo='r2d2' (a noisy DQN is "
            "algo='noisy')"
        )
    if cfg.algo != "r2d2":
        return
    if cfg.compile_learner:
        raise ValueError("compile_learner=True is not allowed with algo='r2d2'; allowed: false")


def choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not allowed; allowed: {', '.join(allowed)}")


def int_at_least(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name}={value!r} is out of range; allowed: an integer >= {low}")


def in_range(name: str, value: Any, low: float, high: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not low <= value <= high:
        raise ValueError(f"{name}={value!r} is out of range; allowed: [{low}, {high}]")


def in_open_range(name: str, value: Any, low: float, high: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not low < value < high:
        raise ValueError(f"{name}={value!r} is out of range; allowed: ({low}, {high}), both ends excluded")


def positive(name: str, value: Any) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} is out of range; allowed: a number > 0")


def at_least(name: str, value: Any, low: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
        raise ValueError(f"{name}={value!r} is out of range; allowed: a number >= {low}")


def at_most(name: str, value: Any, high: float) -> None:
    """A number no larger than ``high`` (a value of another type is left to the type checks)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > high:
        raise ValueError(f"{name}={value!r} is out of range; allowed: at most {high:g}")


def replay_fits(cfg: Any) -> None:
    """A replay that can never hold a batch (or ``learning_starts`` transitions) never learns."""
    if cfg.algo == "r2d2":
        need = max(cfg.sequence_batch * cfg.period, cfg.learning_starts)
        if cfg.replay_capacity < need:
            raise ValueError(
                f"replay_capacity={cfg.replay_capacity!r} is out of range; allowed: an integer >= {need} "
                f"(r2d2 holds replay_capacity/period={cfg.period} sequences; sequence_batch="
                f"{cfg.sequence_batch}, learning_starts={cfg.learning_starts}: learning would never start)"
            )
        shards = max(1, cfg.replay_shards)
        per_shard = math.ceil(math.ceil(cfg.replay_capacity / cfg.period) / shards)
        if cfg.num_actors >= 1 and per_shard < cfg.sequence_batch:
            raise ValueError(
                f"replay_capacity={cfg.replay_capacity!r} is out of range; allowed: an integer >= "
                f"{cfg.sequence_batch * cfg.period * shards} (each of the {shards} replay shards must "
                f"hold sequence_batch={cfg.sequence_batch} sequences of period={cfg.period} steps)"
            )
        return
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


def check_medium_sync(cfg: Any) -> None:
    """ValueError unless ``medium_sync`` is ``none`` or a usable ``shared`` (a distributed run
    on a changing medium: a random walk or a schedule)."""
    choice("medium_sync", cfg.medium_sync, MEDIUM_SYNC)
    if cfg.medium_sync == "none":
        return
    if cfg.num_actors < 1:
        raise ValueError(
            f"medium_sync='shared' needs num_actors >= 1 (a distributed run); num_actors={cfg.num_actors!r}"
        )
    medium = cfg.env_kwargs().get("medium", "static")
    if not (medium == "random_walk" or isinstance(medium, (tuple, list))):
        raise ValueError(
            f"medium_sync='shared' needs a changing medium; env_preset={cfg.env_preset!r} has "
            f"medium={medium!r}; allowed: a random_walk preset (changing) or a schedule"
        )
