"""What ``TrainConfig.validate`` accepts, the code that uses the setting accepts too.

A setting whose range in validate is wider than its consumer's is a traceback after the run
directory exists (``apex_epsilon_base = 1`` passed validate, then every actor refused it). For
each ranged setting: its boundary values, the values just inside and outside them, and the
non-finite ones; each value validate accepts is handed to the setting's consumers, which must
accept it as well.
"""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
import pytest

from apex_pong.agents.build import make_learner
from apex_pong.agents.exploration import exp_epsilon, linear_epsilon
from apex_pong.apex.actor_setup import actor_epsilons
from apex_pong.apex.replay_actor import ReplayShard, make_shard_limiter
from apex_pong.config import TrainConfig
from apex_pong.replay.nstep import NStepAdder
from apex_pong.training.sequential import epsilon_at, make_run_replay

BASE = dict(obs="state", hidden=[8], envs=2, batch_size=4, learning_starts=4, replay_capacity=64)


def _around(*points: float) -> list[float]:
    """Each point, the floats next to it, and the values no range should let through."""
    out = [-1.0, 1e9, math.inf, -math.inf, math.nan]
    for p in points:
        if p == 0:  # the smallest normal floats: a trainer that ran in this process may flush
            out += [p, -sys.float_info.min, sys.float_info.min]  # denormals to zero (DAZ)
        else:
            out += [p, math.nextafter(p, -math.inf), math.nextafter(p, math.inf)]
    return out


def _epsilons(cfg):
    for schedule in ("exp", "linear"):
        epsilon_at(dataclasses.replace(cfg, epsilon_schedule=schedule), 0)
        epsilon_at(dataclasses.replace(cfg, epsilon_schedule=schedule), 10**9)
    exp_epsilon(0, cfg.epsilon0, cfg.epsilon_decay_steps, cfg.epsilon_floor)
    linear_epsilon(0, cfg.epsilon0, cfg.epsilon_floor, cfg.epsilon_decay_steps)


def _apex_epsilons(cfg):
    for actors in (1, 2, 3):
        eps = actor_epsilons(dataclasses.replace(cfg, num_actors=actors), 0, actors)
        assert np.all((eps >= 0) & (eps <= 1))


def _replays(cfg):
    make_run_replay(cfg, (6,))
    ReplayShard(dataclasses.replace(cfg, num_actors=1), (6,), 0)


def _limiter(cfg):
    make_shard_limiter(dataclasses.replace(cfg, num_actors=1))


def _learner(cfg):
    for algo in ("dqn", "noisy"):
        make_learner(dataclasses.replace(cfg, algo=algo, device="cpu"), (6,), 3)


# setting -> (values to try, consumers, other settings the values are tried with)
TABLE = {
    "gamma": (_around(0.0, 1.0), [lambda c: NStepAdder(2, c.n_step, c.gamma)], {}),
    "epsilon0": (_around(0.0, 1.0), [_epsilons], {}),
    "epsilon_floor": (_around(0.0, 1.0), [_epsilons], {}),
    "epsilon_decay_steps": (_around(0.0), [_epsilons], {}),
    "apex_epsilon_base": (_around(0.0, 1.0), [_apex_epsilons], {"num_actors": 2}),
    "apex_epsilon_alpha": (_around(0.0, 7.0), [_apex_epsilons], {"num_actors": 2}),
    "priority_alpha": (_around(0.0, 1.0), [_replays], {}),
    "priority_beta0": (_around(0.0, 1.0), [_replays], {}),
    "priority_eps": (_around(0.0), [_replays], {}),
    "samples_per_insert": (_around(0.0), [_limiter], {"num_actors": 1}),
    "samples_per_insert_tolerance": (_around(0.0), [_limiter], {"num_actors": 1}),
    "noisy_sigma0": (_around(0.0), [_learner], {}),
    "lr": (_around(0.0), [_learner], {}),
    "adam_eps": (_around(0.0), [_learner], {}),
    "grad_clip": (_around(0.0), [_learner], {}),
}


def _accepted(cfg: TrainConfig) -> bool:
    try:
        cfg.validate()
    except ValueError:
        return False
    return True


@pytest.mark.parametrize("name", sorted(TABLE))
def test_what_validate_accepts_its_consumers_accept(name):
    values, consumers, context = TABLE[name]
    accepted = 0
    for value in values:
        cfg = TrainConfig(**BASE, **context, **{name: value})
        if not _accepted(cfg):
            continue
        accepted += 1
        for consume in consumers:
            try:
                consume(cfg)
            except ValueError as exc:
                pytest.fail(f"validate accepts {name}={value!r} but its consumer refuses it: {exc}")
    assert accepted, f"no value of {name} was accepted: the table tries the wrong values"


def test_apex_epsilon_base_is_the_actors_open_interval():
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match=rf"apex_epsilon_base={bad!r} is out of range; allowed: \(0"):
            TrainConfig(apex_epsilon_base=bad).validate()
    TrainConfig(apex_epsilon_base=math.nextafter(1.0, 0.0)).validate()
    TrainConfig(apex_epsilon_base=sys.float_info.min).validate()
