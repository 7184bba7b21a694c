"""NStepAdder: hand-computed tables, termination vs truncation, K envs, and a reference check."""

from __future__ import annotations

import numpy as np
import pytest
from replay_fakes import FakeVectorEnv, transition_key

from apex_pong.replay import NStepAdder, concat_batches, decode_pixels

# ------------------------------------------------------------------ single-env tables
# One env, state obs = [t] (t = steps since the episode began), reward r_t given by the table.
# Each row of `expected`: (emitted after step, obs t, reward, discount, next obs).


def run_single(n: int, gamma: float, rewards: list[float], end: str | None) -> list[tuple]:
    adder = NStepAdder(1, n, gamma, "state")
    adder.reset(np.array([[0.0]]))
    out = []
    last = len(rewards) - 1
    for t, r in enumerate(rewards):
        term = end == "terminated" and t == last
        trunc = end == "truncated" and t == last
        done = term or trunc
        nxt = np.array([[100.0]]) if done else np.array([[t + 1.0]])  # same-step autoreset: new episode
        final = np.array([[t + 1.0]]) if done else None
        batch = adder.add([t], [r], [term], [trunc], nxt, final)
        if batch is not None:
            for i in range(batch["action"].size):
                out.append(
                    (
                        t,
                        float(batch["obs"][i, 0]),
                        float(batch["reward"][i]),
                        float(batch["discount"][i]),
                        float(batch["next_obs"][i, 0]),
                    )
                )
                assert batch["action"][i] == batch["obs"][i, 0]  # action t taken at obs t
    return out


G = 0.5
NSTEP_TABLES = [
    # n = 1: one-step transitions, terminated at the end: discount 0 on the last
    (
        1,
        [1.0, 2.0, 3.0],
        "terminated",
        [(0, 0.0, 1.0, G, 1.0), (1, 1.0, 2.0, G, 2.0), (2, 2.0, 3.0, 0.0, 3.0)],
    ),
    # n = 1, truncated: the last one bootstraps from the final obs with gamma
    (1, [1.0, 2.0], "truncated", [(0, 0.0, 1.0, G, 1.0), (1, 1.0, 2.0, G, 2.0)]),
    # n = 3, terminated after 5 steps: 2 full windows, then the 3 tail transitions, all discount 0
    #   start 0: 1 + .5*2 + .25*3 = 2.75 (gamma^3 = .125, next obs 3)
    #   start 1: 2 + .5*3 + .25*4 = 4.5
    #   start 2: 3 + .5*4 + .25*5 = 6.25 (terminated inside: 0)
    #   start 3: 4 + .5*5 = 6.5;  start 4: 5
    (
        3,
        [1.0, 2.0, 3.0, 4.0, 5.0],
        "terminated",
        [
            (2, 0.0, 2.75, 0.125, 3.0),
            (3, 1.0, 4.5, 0.125, 4.0),
            (4, 2.0, 6.25, 0.0, 5.0),
            (4, 3.0, 6.5, 0.0, 5.0),
            (4, 4.0, 5.0, 0.0, 5.0),
        ],
    ),
    # the same truncated: the tails keep gamma^k (k = 3, 2, 1) and bootstrap from final obs 5
    (
        3,
        [1.0, 2.0, 3.0, 4.0, 5.0],
        "truncated",
        [
            (2, 0.0, 2.75, 0.125, 3.0),
            (3, 1.0, 4.5, 0.125, 4.0),
            (4, 2.0, 6.25, 0.125, 5.0),
            (4, 3.0, 6.5, 0.25, 5.0),
            (4, 4.0, 5.0, 0.5, 5.0),
        ],
    ),
    # an episode shorter than n: only tails (k = 2, 1)
    (3, [1.0, 2.0], "terminated", [(1, 0.0, 2.0, 0.0, 2.0), (1, 1.0, 2.0, 0.0, 2.0)]),
    (3, [1.0, 2.0], "truncated", [(1, 0.0, 2.0, 0.25, 2.0), (1, 1.0, 2.0, 0.5, 2.0)]),
    # no end yet: only the full windows are out, nothing else
    (3, [1.0, 1.0, 1.0, 1.0], None, [(2, 0.0, 1.75, 0.125, 3.0), (3, 1.0, 1.75, 0.125, 4.0)]),
    # one-step episode, n = 3
    (3, [7.0], "terminated", [(0, 0.0, 7.0, 0.0, 1.0)]),
]


@pytest.mark.parametrize(("n", "rewards", "end", "expected"), NSTEP_TABLES)
def test_single_env_tables(n: int, rewards: list[float], end: str | None, expected: list[tuple]) -> None:
    got = run_single(n, G, rewards, end)
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        assert g == pytest.approx(e), (g, e)


def test_gamma_one_and_zero() -> None:
    assert run_single(2, 1.0, [1.0, 2.0, 3.0], "truncated") == [
        (1, 0.0, 3.0, 1.0, 2.0),
        (2, 1.0, 5.0, 1.0, 3.0),
        (2, 2.0, 3.0, 1.0, 3.0),
    ]
    assert run_single(2, 0.0, [1.0, 2.0], None) == [(1, 0.0, 1.0, 0.0, 2.0)]


# ------------------------------------------------------------------ K envs, same-step autoreset
def test_two_envs_ending_at_different_steps_never_mix() -> None:
    # obs = [episode * 10 + t]; env 0 terminates after 2 steps, env 1 truncates after 3; n = 2
    adder = NStepAdder(2, 2, 0.5, "state")
    adder.reset(np.array([[0.0], [0.0]]))
    rewards = [[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]]
    term = [[False, False], [True, False], [False, False], [False, False]]
    trunc = [[False, False], [False, False], [False, True], [False, False]]
    nxt = [[1, 1], [10, 2], [11, 10], [12, 11]]
    final = [None, np.array([[2.0], [0.0]]), np.array([[0.0], [3.0]]), None]
    rows = []
    for t in range(4):
        b = adder.add(
            [t, t], rewards[t], term[t], trunc[t], np.array(nxt[t], dtype=np.float32)[:, None], final[t]
        )
        if b is None:
            continue
        for i in range(b["action"].size):
            rows.append(
                (
                    t,
                    float(b["obs"][i, 0]),
                    float(b["reward"][i]),
                    float(b["discount"][i]),
                    float(b["next_obs"][i, 0]),
                )
            )
    expected = [
        (1, 0.0, 2.0, 0.0, 2.0),  # env 0 ep 0 start 0: 1 + .5*2, terminated
        (1, 1.0, 2.0, 0.0, 2.0),  # env 0 ep 0 tail
        (1, 0.0, 20.0, 0.25, 2.0),  # env 1 ep 0 start 0: 10 + .5*20, full window
        (2, 1.0, 35.0, 0.25, 3.0),  # env 1 start 1: 20 + .5*30, truncated: gamma^2, final obs 3
        (2, 2.0, 30.0, 0.5, 3.0),  # env 1 tail: gamma^1
        (3, 10.0, 5.0, 0.25, 12.0),  # env 0 ep 1 start 0: 3 + .5*4 (nothing from episode 0)
    ]
    assert rows == expected  # all values are exact in binary floating point


@pytest.mark.parametrize("form", ["full", "rows", "object", "list"])
def test_final_obs_forms(form: str) -> None:
    adder = NStepAdder(3, 1, 0.9, "state")
    adder.reset(np.zeros((3, 2)))
    ended = np.array([False, True, True])
    finals = np.array([[0, 0], [5, 5], [7, 7]], dtype=np.float32)
    if form == "full":
        final = finals
    elif form == "rows":
        final = finals[ended]
    elif form == "object":
        final = np.empty(3, dtype=object)
        final[1], final[2] = finals[1], finals[2]
    else:
        final = [None, finals[1], finals[2]]
    b = adder.add([0, 1, 2], [1, 1, 1], [False, True, False], [False, False, True], np.ones((3, 2)), final)
    assert b is not None
    np.testing.assert_array_equal(b["next_obs"], [[1, 1], [5, 5], [7, 7]])
    np.testing.assert_allclose(b["discount"], [0.9, 0.0, 0.9])


# ------------------------------------------------------------------ reference check, random episodes
key = transition_key


def assert_same_transitions(got: list[tuple], expected: list[tuple]) -> None:
    got, expected = sorted(got), sorted(expected)
    assert len(got) == len(expected)
    assert [g[:3] for g in got] == [e[:3] for e in expected]
    np.testing.assert_allclose([g[3:] for g in got], [e[3:] for e in expected], rtol=1e-5, atol=1e-6)


def emitted(batch: dict) -> list[tuple]:
    if "frames" in batch:
        obs, nxt = decode_pixels(batch)
    else:
        obs, nxt = batch["obs"], batch["next_obs"]
    return [
        key(obs[i], batch["action"][i], batch["reward"][i], batch["discount"][i], nxt[i])
        for i in range(len(obs))
    ]


@pytest.mark.parametrize("pixels", [False, True])
@pytest.mark.parametrize(
    ("k", "n", "s", "p_end"), [(1, 1, 4, 0.2), (4, 3, 4, 0.15), (5, 5, 2, 0.3), (3, 2, 1, 0.5)]
)
def test_matches_reference_on_random_episodes(pixels: bool, k: int, n: int, s: int, p_end: float) -> None:
    gamma = 0.9
    env = FakeVectorEnv(k, pixels, s, seed=k * 100 + n, p_end=p_end)
    adder = NStepAdder(k, n, gamma, "pixels" if pixels else "state", frame_stack=s)
    adder.reset(env.reset())
    got: list[tuple] = []
    batches = []
    for step in range(120):
        nxt, rew, term, trunc, final = env.step(np.full(k, step % 3))
        batch = adder.add(
            np.full(k, step % 3), rew, term, trunc, nxt, final if (term | trunc).any() else None
        )
        if batch is not None:
            got += emitted(batch)
            batches.append(batch)
            if pixels:
                assert batch["obs_idx"].dtype == np.int32 and batch["frames"].dtype == np.uint8
                # frames are deduplicated within the batch
                assert len(np.unique(batch["frame_ids"])) == len(batch["frame_ids"])
            else:
                assert batch["obs"].dtype == np.float32
            assert batch["reward"].dtype == np.float32 and batch["discount"].dtype == np.float32
            assert batch["action"].dtype == np.int64
    assert_same_transitions(got, env.reference(n, gamma))
    assert adder.transitions == len(got)
    # merging per-step batches (what an Ape-X actor sends) keeps every transition intact
    merged = concat_batches(batches)
    assert_same_transitions(emitted(merged), got)
    if pixels:
        assert len(np.unique(merged["frame_ids"])) == len(merged["frames"])


def test_pixel_batch_carries_only_needed_frames() -> None:
    # steady state, n = 3, S = 4: one transition per env needs frames t-3 .. t+3 (7), shared by none
    k, n, s = 2, 3, 4
    env = FakeVectorEnv(k, True, s, seed=3, p_end=0.0)
    adder = NStepAdder(k, n, 0.99, "pixels", frame_stack=s)
    adder.reset(env.reset())
    for step in range(6):
        nxt, rew, term, trunc, _ = env.step(np.zeros(k))
        batch = adder.add(np.zeros(k), rew, term, trunc, nxt)
        if step < n - 1:
            assert batch is None
        else:
            assert batch["frames"].shape == (k * (n + s), 5, 6)
            assert batch["stream"].shape == (1,) and batch["stream"][0] == adder.stream_id


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, "num_envs=0"),
        ({"n": 0}, "n=0"),
        ({"gamma": 1.5}, "gamma=1.5"),
        ({"gamma": -0.1}, "gamma=-0.1"),
        ({"obs_type": "rgb"}, "obs_type='rgb'"),
        ({"frame_stack": 0}, "frame_stack=0"),
    ],
)
def test_constructor_validation(kwargs: dict, match: str) -> None:
    args = {"num_envs": 2, "n": 3, "gamma": 0.99} | kwargs
    with pytest.raises(ValueError, match=match) as err:
        NStepAdder(**args)
    assert "allowed" in str(err.value)


def test_add_validation() -> None:
    adder = NStepAdder(2, 2, 0.9, "state")
    with pytest.raises(RuntimeError, match="reset"):
        adder.add([0, 0], [0, 0], [False, False], [False, False], np.zeros((2, 3)))
    adder.reset(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="reward"):
        adder.add([0, 0], [0, 0, 0], [False, False], [False, False], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="next_obs"):
        adder.add([0, 0], [0, 0], [False, False], [False, False], np.zeros((2, 4)))
    with pytest.raises(ValueError, match="final_obs"):
        adder.add([0, 0], [0, 0], [True, False], [False, False], np.zeros((2, 3)))
    pix = NStepAdder(2, 2, 0.9, "pixels", frame_stack=4)
    with pytest.raises(ValueError, match="uint8"):
        pix.reset(np.zeros((2, 4, 8, 8), dtype=np.float32))
