"""``RefractivePongVectorEnv``: K refractive Pong games stepped at once on numpy arrays.

Same keyword arguments, same physics functions (the ``*_batch`` twins in ``physics.py``,
``opponent.py``, ``medium.py``, ``render.py``) and the same per-game random streams as
``RefractivePongEnv``: game i of a vector env reset with ``seed=s`` plays exactly like a single
env reset with ``seed=s + i`` and reset (without a seed) whenever its episode ends.

Autoreset is gymnasium's same-step mode (``docs/internals.md``): when game i ends, ``step``
returns the first observation of its next game in ``obs[i]``, the last observation of the
finished one in ``infos["final_obs"][i]`` (an object array, ``None`` elsewhere, with the mask
``infos["_final_obs"]``) and that step's info in ``infos["final_info"]``. Per-game info values
are arrays with a leading K axis, each with its gymnasium ``_key`` mask.

Observations are new arrays every step (the previous ones are never written again): pixels
``(K, frame_stack, 84, 84)`` uint8 (the history shifted by one frame, the newest drawn for all
K games in one fancy-index assignment), state ``(K, 6)`` float32, state-positions
``(K, 4 * frame_stack)`` float32 (the history shifted by one frame of 4 positions).

An external ``Medium`` object given as ``medium=`` is shared by all K games and stepped once
per vector step (with the vector env's own generator); schedules are counted in vector steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from apex_pong.envs.medium import ScheduleMedium, random_walk_step_batch
from apex_pong.envs.opponent import agent_move_batch, opponent_move_batch
from apex_pong.envs.params import NORMAL_BLOCK, RANDOM_WALK_HIGH, RANDOM_WALK_LOW, Geometry, make_params
from apex_pong.envs.physics import advance_balls, serve_velocity
from apex_pong.envs.pong import POSITIONS_DIM, STATE_DIM, observation_space_for
from apex_pong.envs.render import OBS_SIZE, PixelLayout, draw_frames, render_rgb

_FRAME = OBS_SIZE * OBS_SIZE


class RefractivePongVectorEnv(VectorEnv):
    """K games of ``RefractivePongEnv`` as one ``gymnasium.vector.VectorEnv``.

    Args:
        num_envs: K, the number of games (>= 1).
        **kwargs: the ``RefractivePongEnv`` keyword arguments (same defaults, same validation).

    ``step(actions)`` takes K actions (0 no-op, 1 up, 2 down) and returns ``(obs, rewards,
    terminations, truncations, infos)`` with rewards float32 ``(K,)``.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        "render_fps": 30,
        "autoreset_mode": AutoresetMode.SAME_STEP,
    }

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is out of range; allowed: an integer >= 1")
        p = make_params(**kwargs)
        k = int(num_envs)
        self.num_envs = k
        self.params = p
        self.render_mode = p.render_mode
        self.geometry = g = Geometry.from_params(p)
        self._g = g.as_tuple()
        self._layout = PixelLayout.from_geometry(g, p.paddle_height)
        self._pixels = p.obs_type == "pixels"
        self._positions = p.obs_type == "state-positions"
        self.single_observation_space = observation_space_for(p)
        self.single_action_space = spaces.Discrete(3)
        self.observation_space = batch_space(self.single_observation_space, k)
        self.action_space = spaces.MultiDiscrete(np.full(k, 3))
        self._dy = np.array([0.0, -p.paddle_speed, p.paddle_speed])
        self._center = g.height / 2
        self._mkind = p.medium_kind
        rs = p.refraction_speed
        self._rw = (p.medium_sigma, RANDOM_WALK_LOW * rs, RANDOM_WALK_HIGH * rs)
        self.medium = None
        if self._mkind == "schedule":
            self.medium = ScheduleMedium(p.medium)  # one counter: the games step in lockstep
        elif self._mkind == "external":
            self.medium = p.medium
        self._medium_rng = np.random.default_rng()
        self._rngs = [np.random.default_rng() for _ in range(k)]
        self._zbuf = np.zeros((k, NORMAL_BLOCK))
        self._zptr = np.full(k, NORMAL_BLOCK, dtype=np.int64)
        self._rows = np.arange(k)
        self._base = self._rows * (p.frame_stack * _FRAME) + (p.frame_stack - 1) * _FRAME
        z = np.zeros(k)
        self._bx, self._by, self._bvx, self._bvy = z.copy(), z.copy(), z.copy(), z.copy()
        self._inside = np.zeros(k, dtype=bool)
        self._ly, self._ry = np.full(k, self._center), np.full(k, self._center)
        self._aim = z.copy()
        self._aimed = np.zeros(k, dtype=bool)
        self._score = np.zeros((k, 2), dtype=np.int64)
        self._steps = np.zeros(k, dtype=np.int64)
        self._speed = np.full(k, self._initial_speed())
        self._obs: np.ndarray | None = None

    # -- randomness -------------------------------------------------------------------------

    def _normals(self, rows: np.ndarray) -> np.ndarray:
        """Next standard-normal draw of each game in ``rows`` (distinct indices)."""
        ptr = self._zptr[rows]
        empty = ptr >= NORMAL_BLOCK
        if empty.any():
            for i in rows[empty].tolist():
                self._zbuf[i] = self._rngs[i].standard_normal(NORMAL_BLOCK)
            ptr = np.where(empty, 0, ptr)
        self._zptr[rows] = ptr + 1
        return self._zbuf[rows, ptr]

    def _initial_speed(self) -> float:
        if self.medium is not None:
            return float(self.medium.speed)
        return self.params.refraction_speed

    # -- gymnasium API ----------------------------------------------------------------------

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        k = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * k
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(k)]
        else:
            seeds = list(seed)
            if len(seeds) != k:
                raise ValueError(f"seed has {len(seeds)} entries; allowed: one per game ({k})")
        if seed is not None:
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
            self._zptr[:] = NORMAL_BLOCK
            self._medium_rng = seeding.np_random(seeds[0])[0]
            if self._mkind == "schedule":
                self.medium.restart()
            self._np_random, self._np_random_seed = seeding.np_random(seeds[0])
        rows = self._rows
        self._begin_games(rows)
        if self._pixels:
            obs = np.zeros((k, self.params.frame_stack, OBS_SIZE, OBS_SIZE), dtype=np.uint8)
            self._fill_first_frames(obs, rows)
        elif self._positions:
            obs = np.tile(self._positions_obs(), self.params.frame_stack)
        else:
            obs = self._state_obs()
        self._obs = obs
        return obs, self._infos()

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("step() called before reset()")
        a = np.asarray(actions)
        k = self.num_envs
        if a.shape != (k,) or a.dtype.kind not in "iu" or (a.min() < 0) or (a.max() > 2):
            raise ValueError(f"actions={actions!r} must be {k} integers in [0, 2] (no-op, up, down)")
        p = self.params
        g = self.geometry
        # 1. paddles
        ry = agent_move_batch(self._ry, self._dy[a], g.paddle_lo, g.paddle_hi)
        ly = opponent_move_batch(
            self._ly,
            self._by,
            self._bvx,
            self._aim,
            g.reach,
            p.opponent_speed,
            self._center,
            g.paddle_lo,
            g.paddle_hi,
        )
        # 2. medium
        bvx, bvy, inside = self._bvx, self._bvy, self._inside
        s = self._speed
        kind = self._mkind
        if kind != "static":
            if kind == "random_walk":
                sigma, low, high = self._rw
                s_new = random_walk_step_batch(s, self._normals(self._rows), sigma, low, high)
            else:
                s_new = np.full(k, float(self.medium.step(self._medium_rng)))
            change = inside & (s_new != s)
            if change.any():
                f = np.where(change, s_new / s, 1.0)
                bvx = bvx * f
                bvy = bvy * f
            s = self._speed = s_new
        # 3. balls
        bx, by, bvx, bvy, inside, outcome, _ = advance_balls(
            self._bx, self._by, bvx, bvy, inside, s, ly, ry, self._g
        )
        self._bx, self._by, self._bvx, self._bvy, self._inside = bx, by, bvx, bvy, inside
        self._ly, self._ry = ly, ry
        # 4. points, episode end, serves
        rewards = outcome.astype(np.float32)
        score = self._score
        if outcome.any():
            score[:, 0] += outcome > 0
            score[:, 1] += outcome < 0
        terminated = (score[:, 0] >= p.points_to_win) | (score[:, 1] >= p.points_to_win)
        serve = np.flatnonzero((outcome != 0) & ~terminated)
        if serve.size:
            self._serve(serve)
        # 5. opponent aims at balls that start towards it
        towards = (self._bvx < 0.0) & ~terminated
        new_aim = np.flatnonzero(towards & ~self._aimed)
        if new_aim.size:
            self._aim[new_aim] = p.opponent_noise * self._normals(new_aim)
        self._aimed = np.where(terminated, self._aimed, towards)
        self._steps += 1
        if p.max_episode_steps is not None:
            truncated = ~terminated & (self._steps >= p.max_episode_steps)
        else:
            truncated = np.zeros(k, dtype=bool)
        done = terminated | truncated
        # observations
        if self._pixels:
            prev = self._obs
            obs = np.empty_like(prev)
            obs[:, :-1] = prev[:, 1:]
            obs[:, -1] = 0
            draw_frames(obs.reshape(-1), self._base, bx, by, ly, ry, self._layout)
        elif self._positions:
            prev = self._obs
            obs = np.empty_like(prev)
            obs[:, :-POSITIONS_DIM] = prev[:, POSITIONS_DIM:]
            obs[:, -POSITIONS_DIM:] = self._positions_obs()
        else:
            obs = self._state_obs()
        infos = self._infos()
        if done.any():
            ended = np.flatnonzero(done)
            final_obs = np.full(k, None, dtype=object)
            for i in ended.tolist():
                final_obs[i] = obs[i].copy()
            infos["final_obs"] = final_obs
            infos["_final_obs"] = done.copy()
            final_info = {key: infos[key] for key in ("ball_pos", "ball_vel", "medium_speed", "score")}
            final_info.update({f"_{key}": done.copy() for key in list(final_info)})
            infos["final_info"] = final_info
            infos["_final_info"] = done.copy()
            self._begin_games(ended)
            if self._pixels:
                self._fill_first_frames(obs, ended)
            elif self._positions:
                obs[ended] = np.tile(self._positions_obs()[ended], self.params.frame_stack)
            else:
                obs[ended] = self._state_obs()[ended]
            fresh = self._infos()
            for key in ("ball_pos", "ball_vel", "medium_speed", "score"):
                infos[key] = fresh[key]
        self._obs = obs
        return obs, rewards, terminated, truncated, infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        return tuple(
            render_rgb(
                self.geometry,
                self.params.paddle_height,
                float(self._bx[i]),
                float(self._by[i]),
                float(self._ly[i]),
                float(self._ry[i]),
                float(self._speed[i]),
                (int(self._score[i, 0]), int(self._score[i, 1])),
            )
            for i in range(self.num_envs)
        )

    # -- internals --------------------------------------------------------------------------

    def _begin_games(self, rows: np.ndarray) -> None:
        """Start a new game in ``rows``: as ``RefractivePongEnv.reset`` after its seeding."""
        if self._mkind == "random_walk":
            self._speed[rows] = self.params.refraction_speed
        elif self.medium is not None:
            self._speed[rows] = float(self.medium.speed)
        self._score[rows] = 0
        self._steps[rows] = 0
        self._ly[rows] = self._center
        self._ry[rows] = self._center
        self._serve(rows)

    def _serve(self, rows: np.ndarray) -> None:
        """The opponents of ``rows`` serve (as ``RefractivePongEnv._serve``)."""
        g = self.geometry
        x = g.left_contact
        inside = g.x0 < x < g.x1
        z = self._normals(rows).tolist()
        speeds = self._speed[rows].tolist()
        for j, i in enumerate(rows.tolist()):
            speed = self.params.ball_speed * (speeds[j] if inside else 1.0)
            self._bvx[i], self._bvy[i] = serve_velocity(z[j], speed, g.max_angle)
        self._bx[rows] = x
        self._by[rows] = self._ly[rows]
        self._inside[rows] = inside
        self._aim[rows] = 0.0
        self._aimed[rows] = False

    def _fill_first_frames(self, obs: np.ndarray, rows: np.ndarray) -> None:
        """Stacks of ``rows`` become their first frame repeated ``frame_stack`` times."""
        obs[rows] = 0
        flat = obs.reshape(-1)
        draw_frames(
            flat,
            self._base[rows],
            self._bx[rows],
            self._by[rows],
            self._ly[rows],
            self._ry[rows],
            self._layout,
        )
        obs[rows, :-1] = obs[rows, -1:]

    def _positions_obs(self) -> np.ndarray:
        """This step's positions frame of every game ``(K, 4)``: the state's position entries."""
        ky = 2.0 / self.geometry.height
        out = np.empty((self.num_envs, POSITIONS_DIM), dtype=np.float32)
        out[:, 0] = 2.0 * self._bx - 1.0
        out[:, 1] = ky * self._by - 1.0
        out[:, 2] = ky * self._ry - 1.0
        out[:, 3] = ky * self._ly - 1.0
        return out

    def _state_obs(self) -> np.ndarray:
        g = self.geometry
        ky = 2.0 / g.height
        kv = 1.0 / g.vmax
        out = np.empty((self.num_envs, STATE_DIM), dtype=np.float32)
        out[:, 0] = 2.0 * self._bx - 1.0
        out[:, 1] = ky * self._by - 1.0
        out[:, 2] = kv * self._bvx
        out[:, 3] = kv * self._bvy
        out[:, 4] = ky * self._ry - 1.0
        out[:, 5] = ky * self._ly - 1.0
        return out

    def _infos(self) -> dict[str, Any]:
        k = self.num_envs
        return {
            "ball_pos": np.stack([self._bx, self._by], axis=1),
            "ball_vel": np.stack([self._bvx, self._bvy], axis=1),
            "medium_speed": self._speed.copy(),
            "score": self._score.copy(),
            "_ball_pos": np.ones(k, dtype=bool),
            "_ball_vel": np.ones(k, dtype=bool),
            "_medium_speed": np.ones(k, dtype=bool),
            "_score": np.ones(k, dtype=bool),
        }
