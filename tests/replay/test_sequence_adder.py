"""SequenceAdder: a hand-computed episode, terminated vs truncated, K games, and a reference check."""

from __future__ import annotations

import numpy as np
import pytest
from replay_fakes import FakeVectorEnv

from apex_pong.replay import batch_size, concat_batches
from apex_pong.replay.sequence import (
    DEFAULT_BURN_IN,
    DEFAULT_PERIOD,
    DEFAULT_UNROLL,
    SequenceAdder,
    sequence_obs,
)

H = 4  # recurrent state size in these tests


def fake_state(k: int, episode: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A state that names its game, episode and step: h = [i + .5, episode, t, 1], c = -h."""
    h = np.stack([np.arange(k) + 0.5, episode, t, np.ones(k)], axis=1).astype(np.float32)
    return h, -h


def run_single(burn_in: int, unroll: int, period: int, steps: int, end: str | None) -> list[dict]:
    """One game, state obs [t], reward 10 + t, action t % 3, a state naming the step."""
    adder = SequenceAdder(1, burn_in=burn_in, unroll=unroll, period=period)
    adder.reset(np.array([[0.0]]))
    out = []
    for t in range(steps):
        last = t == steps - 1
        term, trunc = end == "terminated" and last, end == "truncated" and last
        nxt = np.array([[100.0]]) if (term or trunc) else np.array([[t + 1.0]])  # same-step autoreset
        final = np.array([[t + 1.0]]) if (term or trunc) else None
        h = np.full((1, H), t + 0.25, dtype=np.float32)
        batch = adder.add([t % 3], [10.0 + t], [term], [trunc], nxt, final, state=(h, -h))
        if batch is not None:
            out += [{key: value[i] for key, value in batch.items()} for i in range(batch_size(batch))]
    return out


def test_defaults_are_r2d2s_halved() -> None:
    # R2D2 on Atari: burn-in 40, unroll 80, period 40; here half of each (see the module docstring).
    assert (DEFAULT_BURN_IN, DEFAULT_UNROLL, DEFAULT_PERIOD) == (20, 40, 20)
    adder = SequenceAdder(2)
    assert (adder.burn_in, adder.unroll, adder.period, adder.sequence_length) == (20, 40, 20, 60)


def test_one_episode_by_hand_terminated() -> None:
    # burn_in 2, unroll 3, period 2: sequence k covers episode steps 2k - 2 .. 2k + 2 and trains
    # on 2k .. 2k + 2 (positions 2..4). An episode of 6 steps (0..5) that terminates.
    seqs = run_single(2, 3, 2, 6, "terminated")
    assert [int(s["start"]) for s in seqs] == [-2, 0, 2]
    s0, s1, s2 = seqs
    # k = 0: front-padded by the burn-in, emitted after step 2; the unroll begins the episode
    assert s0["mask"].tolist() == [False, False, True, True, True]
    assert s0["episode_start"].tolist() == [False, False, True, False, False]
    assert s0["obs"][:, 0].tolist() == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]  # padding, obs 0..2, next obs 3
    assert s0["action"].tolist() == [0, 0, 0, 1, 2]
    assert s0["reward"].tolist() == [0.0, 0.0, 10.0, 11.0, 12.0]
    assert not s0["terminated"].any()
    assert s0["state_h"].tolist() == [0.0] * H and s0["state_c"].tolist() == [0.0] * H
    # k = 1: steps 0..4 (its burn-in is the episode's first two steps), zero state: it starts the episode
    assert s1["mask"].all() and s1["episode_start"].tolist() == [True, False, False, False, False]
    assert s1["obs"][:, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert s1["reward"].tolist() == [10.0, 11.0, 12.0, 13.0, 14.0]
    assert s1["state_h"].tolist() == [0.0] * H
    # k = 2: steps 2..5, the episode's tail, padded at the back; terminated at its last step;
    # the state is the one the actor passed with step 2; obs 6 (the final obs) after step 5
    assert s2["mask"].tolist() == [True, True, True, True, False]
    assert s2["terminated"].tolist() == [False, False, False, True, False]
    assert not s2["episode_start"].any()
    assert s2["obs"][:, 0].tolist() == [2.0, 3.0, 4.0, 5.0, 6.0, 0.0]
    assert s2["action"].tolist() == [2, 0, 1, 2, 0]
    assert s2["reward"].tolist() == [12.0, 13.0, 14.0, 15.0, 0.0]
    assert s2["state_h"].tolist() == [2.25] * H and s2["state_c"].tolist() == [-2.25] * H
    # k = 3 would train on steps 6.. only: not emitted. Every step lies in some unroll.
    trained = {int(s["start"]) + j for s in seqs for j in range(2, 5) if s["mask"][j]}
    assert trained == set(range(6))


def test_truncated_tail_keeps_its_final_obs_and_is_not_terminal() -> None:
    seqs = run_single(2, 3, 2, 6, "truncated")
    assert not any(s["terminated"].any() for s in seqs)
    assert seqs[-1]["obs"][:, 0].tolist() == [2.0, 3.0, 4.0, 5.0, 6.0, 0.0]
    assert seqs[-1]["mask"].tolist() == [True, True, True, True, False]


def test_running_episode_emits_full_sequences_only() -> None:
    seqs = run_single(2, 3, 2, 6, None)
    assert [int(s["start"]) for s in seqs] == [-2, 0]  # k = 2 (steps 2..6) is not complete yet


def test_an_episode_shorter_than_the_burn_in_is_still_trained() -> None:
    seqs = run_single(4, 2, 2, 1, "terminated")
    assert len(seqs) == 1
    s = seqs[0]
    assert s["mask"].tolist() == [False] * 4 + [True, False]
    assert s["episode_start"].tolist() == [False] * 4 + [True, False]
    assert s["terminated"].tolist() == [False] * 4 + [True, False]
    assert s["obs"][:, 0].tolist() == [0.0] * 4 + [0.0, 1.0, 0.0]


def test_no_overlap_and_no_burn_in_tile_the_episode() -> None:
    seqs = run_single(0, 3, 3, 7, "terminated")
    assert [int(s["start"]) for s in seqs] == [0, 3, 6]
    assert [s["mask"].sum() for s in seqs] == [3, 3, 1]
    assert seqs[0]["episode_start"].tolist() == [True, False, False]


def reference(env: FakeVectorEnv, states: dict, burn_in: int, unroll: int, period: int, s_: int) -> list:
    """Every sequence the adder must have emitted, built from the env's recorded episodes."""
    length = burn_in + unroll
    out = []
    for ep in [*env.done_episodes, *env.current]:
        m = len(ep["rewards"])
        ended = ep["end"] is not None
        k = 0
        while k * period <= m - 1:
            full = k * period + unroll - 1 <= m - 1
            if not (full or ended):
                break
            s = k * period - burn_in
            u = s + np.arange(length)
            mask = (u >= 0) & (u < m)
            seq = {
                "action": np.where(mask, [ep["actions"][x] if 0 <= x < m else 0 for x in u], 0),
                "reward": np.where(mask, [ep["rewards"][x] if 0 <= x < m else 0.0 for x in u], 0.0).astype(
                    np.float32
                ),
                "mask": mask,
                "terminated": (u == m - 1) & (ep["end"] == "terminated"),
                "episode_start": u == 0,
                "start": s,
            }
            h = states[ep["key"], s] if s > 0 else np.zeros(H, dtype=np.float32)
            seq["state_h"], seq["state_c"] = h, (-h if s > 0 else h)
            last_obs = min(s + length, m)  # the obs after the last valid step
            if env.pixels:
                f = s + np.arange(length + s_)
                frames = [ep["frames"][x] if 0 <= x <= last_obs + s_ - 1 else None for x in f]
                zero = np.zeros_like(ep["frames"][0])
                seq["obs_frames"] = np.stack([zero if fr is None else fr for fr in frames])
            else:
                uo = s + np.arange(length + 1)
                zero = np.zeros_like(ep["obs"][0])
                seq["obs"] = np.stack([ep["obs"][x] if 0 <= x <= last_obs else zero for x in uo])
            out.append(seq)
            k += 1
    return out


def signature(seq: dict) -> tuple:
    keys = sorted(seq)
    return tuple((key, np.asarray(seq[key]).astype(np.float64).tobytes()) for key in keys)


@pytest.mark.parametrize(
    ("pixels", "k", "burn_in", "unroll", "period", "p_end"),
    [
        (False, 3, 2, 4, 2, 0.08),
        (False, 4, 3, 5, 5, 0.15),  # no overlap, odd sizes
        (False, 2, 0, 4, 1, 0.1),  # no burn-in, a sequence every step
        (False, 3, 6, 3, 2, 0.3),  # burn-in longer than the unroll, short episodes
        (True, 3, 2, 4, 2, 0.08),
        (True, 2, 3, 3, 1, 0.2),
    ],
)
def test_matches_reference_on_random_episodes(pixels, k, burn_in, unroll, period, p_end) -> None:
    s_ = 2
    env = FakeVectorEnv(k, pixels, s_, seed=k + burn_in + unroll, p_end=p_end)
    adder = SequenceAdder(
        k,
        burn_in=burn_in,
        unroll=unroll,
        period=period,
        obs_type="pixels" if pixels else "state",
        frame_stack=s_,
    )
    obs = env.reset()
    adder.reset(obs)
    rng = np.random.default_rng(0)
    states: dict = {}
    key = [(i, 0) for i in range(k)]
    for i in range(k):
        env.current[i]["key"] = key[i]
    got = []
    for _ in range(150):
        h, c = fake_state(k, env.episode.copy(), env.t.copy())
        for i in range(k):
            states[key[i], int(env.t[i])] = h[i]
        actions = rng.integers(0, 3, k)
        obs, rew, term, trunc, final = env.step(actions)
        batch = adder.add(actions, rew, term, trunc, obs, final, state=(h, c))
        for i in range(k):
            if term[i] or trunc[i]:
                key[i] = (i, int(env.episode[i]))
                env.current[i]["key"] = key[i]
        if batch is not None:
            assert set(batch) == {
                "obs_frames" if pixels else "obs",
                "action",
                "reward",
                "terminated",
                "mask",
                "episode_start",
                "state_h",
                "state_c",
                "start",
            }
            got += [{kk: v[j] for kk, v in batch.items()} for j in range(batch_size(batch))]
    if pixels:
        for ep in [*env.done_episodes, *env.current]:
            ep["frames"] = [ep["obs"][0][j] for j in range(s_)] + [o[-1] for o in ep["obs"][1:]]
    want = reference(env, states, burn_in, unroll, period, s_)
    assert len(env.done_episodes) >= 3
    assert len(got) == adder.sequences == len(want)
    assert sorted(map(signature, got)) == sorted(map(signature, want))


def test_every_step_of_an_episode_is_trained_between_once_and_ceil_u_over_p() -> None:
    burn_in, unroll, period = 3, 5, 2
    env = FakeVectorEnv(3, False, 1, seed=5, p_end=0.05)
    adder = SequenceAdder(3, burn_in=burn_in, unroll=unroll, period=period)
    adder.reset(env.reset())
    counts: dict = {}
    for _ in range(300):
        h, c = fake_state(3, env.episode.copy(), env.t.copy())
        obs, rew, term, trunc, final = env.step(np.zeros(3, dtype=np.int64))
        batch = adder.add(np.zeros(3), rew, term, trunc, obs, final, state=(h, c))
        for j in range(0 if batch is None else batch_size(batch)):
            for pos in range(burn_in, burn_in + unroll):
                if batch["mask"][j, pos]:
                    env_i, episode, t = batch["obs"][j, pos]
                    counts[env_i, episode, t] = counts.get((env_i, episode, t), 0) + 1
    for ep in env.done_episodes:
        env_i, episode = ep["obs"][0][:2]
        got = [counts.get((env_i, episode, float(t)), 0) for t in range(len(ep["rewards"]))]
        assert min(got) >= 1 and max(got) <= -(-unroll // period), got


def test_pixel_stacks_rebuilt_from_the_frames() -> None:
    s_ = 3
    env = FakeVectorEnv(2, True, s_, seed=3, p_end=0.1)
    adder = SequenceAdder(2, burn_in=2, unroll=3, period=2, obs_type="pixels", frame_stack=s_)
    first = env.reset()
    adder.reset(first)
    seen = []
    for _ in range(40):
        h, c = fake_state(2, env.episode.copy(), env.t.copy())
        obs, rew, term, trunc, final = env.step(np.zeros(2, dtype=np.int64))
        batch = adder.add(np.zeros(2), rew, term, trunc, obs, final, state=(h, c))
        if batch is not None:
            seen.append(batch)
    batch = concat_batches(seen)
    stacks = sequence_obs(batch, s_)
    assert stacks.shape == (batch_size(batch), 6, s_, 5, 6) and stacks.dtype == np.uint8
    every_obs = {o.tobytes() for ep in [*env.done_episodes, *env.current] for o in ep["obs"]}
    for j in range(batch_size(batch)):
        start = int(batch["start"][j])
        last = int(np.flatnonzero(batch["mask"][j])[-1])
        for pos in range(max(0, -start), last + 2):  # every valid obs, the bootstrap one included
            assert stacks[j, pos].tobytes() in every_obs
    # state batches: the obs as they are
    state_batch = {"obs": np.zeros((2, 6, 3), dtype=np.float32)}
    assert sequence_obs(state_batch, 4) is state_batch["obs"]


def test_merged_batches_count_sequences() -> None:
    a = run_single(2, 3, 2, 6, "terminated")
    batch = concat_batches([_stack(a[:1]), _stack(a[1:])])
    assert batch_size(batch) == 3 and batch["obs"].shape == (3, 6, 1)


def _stack(seqs: list[dict]) -> dict:
    return {key: np.stack([s[key] for s in seqs]) for key in seqs[0]}


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, "num_envs=0"),
        ({"burn_in": -1}, "burn_in=-1"),
        ({"burn_in": 1.5}, "burn_in=1.5"),
        ({"unroll": 0}, "unroll=0"),
        ({"period": 0}, "period=0"),
        ({"unroll": 4, "period": 5}, "period=5"),
        ({"obs_type": "rgb"}, "obs_type='rgb'"),
        ({"frame_stack": 0}, "frame_stack=0"),
    ],
)
def test_bad_settings(kwargs, match) -> None:
    args = {"num_envs": 2, **kwargs}
    with pytest.raises(ValueError, match=rf"{match}.*allowed"):
        SequenceAdder(args.pop("num_envs"), **args)


def test_bad_steps() -> None:
    adder = SequenceAdder(2, burn_in=1, unroll=2, period=1)
    h = np.zeros((2, H), dtype=np.float32)
    with pytest.raises(RuntimeError, match="reset"):
        adder.add([0, 0], [0, 0], [False, False], [False, False], np.zeros((2, 3)), state=(h, h))
    adder.reset(np.zeros((2, 3)))
    step = ([0, 0], [0.0, 0.0], [False, False], [False, False], np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"state.*allowed: \(h, c\)"):
        adder.add(*step, state=h)
    with pytest.raises(ValueError, match=r"state.*allowed: \(h, c\)"):
        adder.add(*step, state=(h, np.zeros((2, H + 1))))
    with pytest.raises(ValueError, match=r"next_obs .*allowed"):
        adder.add([0, 0], [0.0, 0.0], [False, False], [False, False], np.zeros((2, 4)), state=(h, h))
    with pytest.raises(ValueError, match=r"action has shape .*allowed"):
        adder.add([0], [0.0, 0.0], [False, False], [False, False], np.zeros((2, 3)), state=(h, h))
    with pytest.raises(ValueError, match="final_obs"):
        adder.add([0, 0], [0.0, 0.0], [True, False], [False, False], np.zeros((2, 3)), state=(h, h))
    adder.add(*step, state=(h, h))  # the state's size is fixed by the first step
    with pytest.raises(ValueError, match=r"state.*allowed: \(h, c\), each \(2, 4\)"):
        adder.add(*step, state=(np.zeros((2, 5)), np.zeros((2, 5))))
