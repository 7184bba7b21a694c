"""``RefractivePongEnv``: Pong with a refractive layer in the middle (one game, gymnasium.Env).

The single env runs on Python floats end to end (see ``physics.py`` for why) and keeps its
pixel frame stack inside itself without copying history. It is written for speed: read
``step`` top to bottom as the spec of one env step.

Departures from the paper (Pegg, Aggarwal, Li, "Reinforcement Learning for Underwater
Communication"): the paper gives the actions, the rewards, first-to-20 and a 4-frame stack, but
not the physics, the opponent, the ball speed or the frame size. Here the agent sees 84x84
grayscale frames (the paper's network took the 400x300 window); the transmitter (opponent)
serves every point, which is the signal being sent; the physics is exact-time and Snell's law
(``physics.py``); the opponent is ``opponent.py``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from apex_pong.envs.medium import RandomWalkMedium, ScheduleMedium
from apex_pong.envs.params import (
    BALL_RADIUS,
    DEFAULTS,
    NORMAL_BLOCK,
    RANDOM_WALK_HIGH,
    RANDOM_WALK_LOW,
    EnvParams,
    Geometry,
    make_params,
)
from apex_pong.envs.physics import advance_ball, serve_velocity
from apex_pong.envs.render import BALL_VALUE, OBS_SIZE, PADDLE_VALUE, PixelLayout, draw_frame, render_rgb

# Actions: 0 no-op, 1 up (towards y = 0, the top of the picture), 2 down.
NOOP, UP, DOWN = 0, 1, 2
STATE_DIM = 6
STATE_LAYOUT = ("ball_x", "ball_y", "ball_vx", "ball_vy", "agent_y", "opponent_y")
#: One frame of ``obs_type="state-positions"``: the state without its velocities.
POSITIONS_DIM = 4
POSITIONS_LAYOUT = ("ball_x", "ball_y", "agent_y", "opponent_y")
_CHUNK_FRAMES = 256  # frames per pixel chunk (see _push_frame)


def observation_space_for(p: EnvParams) -> spaces.Box:
    """The observation space of one game for validated parameters."""
    if p.obs_type == "pixels":
        return spaces.Box(0, 255, (p.frame_stack, OBS_SIZE, OBS_SIZE), np.uint8)
    if p.obs_type == "state-positions":
        return spaces.Box(-1.0, 1.0, (POSITIONS_DIM * p.frame_stack,), np.float32)
    # Velocities are divided by max_ball_speed: within [-1, 1] outside the layer, scaled by the
    # layer's speed inside it (a little headroom for rounding).
    vb = np.float32(1.05 * max(1.0, p.medium_max_speed))
    low = np.array([-1, -1, -vb, -vb, -1, -1], dtype=np.float32)
    return spaces.Box(low, -low, (STATE_DIM,), np.float32)


def state_vector(
    bx: float, by: float, bvx: float, bvy: float, agent_y: float, opponent_y: float, g: Geometry
) -> list[float]:
    """The state observation's entries (see ``STATE_LAYOUT``), normalised to about [-1, 1]."""
    ky = 2.0 / g.height
    kv = 1.0 / g.vmax
    return [2.0 * bx - 1.0, ky * by - 1.0, kv * bvx, kv * bvy, ky * agent_y - 1.0, ky * opponent_y - 1.0]


def positions_vector(bx: float, by: float, agent_y: float, opponent_y: float, g: Geometry) -> list[float]:
    """One frame of the positions-only observation (see ``POSITIONS_LAYOUT``), scaled as the state's."""
    ky = 2.0 / g.height
    return [2.0 * bx - 1.0, ky * by - 1.0, ky * agent_y - 1.0, ky * opponent_y - 1.0]


class RefractivePongEnv(gym.Env):
    """Pong whose ball crosses a refractive layer; the agent is the receiver (right paddle).

    ## Description

    A proof of concept for underwater acoustic communication (Pegg et al.): a transmitter (the
    scripted opponent, left paddle) sends a signal (the ball) through water whose middle band
    (the *layer*) carries it at a different speed; the receiver (the agent, right paddle) moves
    up and down to catch it. Crossing the layer's boundaries the ball refracts by Snell's law
    (speed times ``v2 / v1``, ``sin t2 = sin t1 * v2 / v1``, total reflection where that exceeds
    1). Events inside a step (boundary crossings, wall and paddle hits, goals) are resolved at
    their exact times, so trajectories do not depend on the step length. Where the ball meets a
    paddle sets its outgoing angle (up to ``max_bounce_angle``) and each hit speeds it up by
    ``hit_speedup`` up to ``max_ball_speed``. The medium can be static, a random walk or a
    schedule, or an external ``Medium`` object (for one medium shared by many envs).

    Field: 1.0 wide and ``aspect_ratio`` high, the same unit on both axes; x runs from the
    opponent's goal line (0) to the agent's (1), y from the top (0) down. Paddles' faces are
    0.04 inside the goal lines; a ball at the default speed crosses the field in about 36-56
    steps (depending on its angle), so a missed serve is a point of about 40 steps.

    ## Action Space

    ``Discrete(3)``: 0 no-op, 1 up (towards y = 0), 2 down; the paddle moves ``paddle_speed``.

    ## Observation Space

    - ``obs_type="pixels"``: ``Box(0, 255, (frame_stack, 84, 84), uint8)``, oldest frame first;
      ball (255) and paddles (170) on black; the layer is not drawn. Every observation is a
      new array that the env never writes again (consecutive stacks share no memory).
    - ``obs_type="state"``: ``Box((6,), float32)``: ball x, ball y, ball vx, ball vy, agent
      paddle y, opponent paddle y. Positions map the field to [-1, 1] (``2x - 1``,
      ``2y / aspect_ratio - 1``), velocities are per step divided by ``max_ball_speed``. The
      medium's speed is never part of the observation (the paper's POMDP point).
    - ``obs_type="state-positions"``: ``Box(-1, 1, (4 * frame_stack,), float32)``: the last
      ``frame_stack`` frames of ball x, ball y, agent paddle y, opponent paddle y (the state's
      positions, scaled the same, no velocities), oldest frame first; a reset fills the stack
      with the first frame. The ball's speed, which the layer changes, is never given: it must
      be inferred from the positions over time (``frame_stack=1`` hides it entirely).

    ## Rewards

    +1 when the agent scores (the ball crosses x = 0), -1 when the opponent scores (x = 1),
    otherwise 0.

    ## Starting State

    Both paddles at mid height, score 0-0; the ball is served from the opponent's paddle towards
    the agent at ``ball_speed`` and an angle drawn from the seeded stream. Every point starts
    with such a serve, from wherever the opponent's paddle is.

    ## Episode End

    Terminated when either side reaches ``points_to_win``; truncated after
    ``max_episode_steps`` steps (None: never).

    ## Arguments

    - ``obs_type="pixels"``: ``"pixels"``, ``"state"`` or ``"state-positions"``.
    - ``frame_stack=4``: frames per pixel or positions observation, 1..32 (``"state"`` has none).
    - ``refraction_speed=1.0``: the layer's speed relative to outside, in (0, 10].
    - ``layer=(0.4, 0.6)``: the layer's extent in x, ``0 <= x0 < x1 <= 1``.
    - ``medium="static"``: ``"static"``, ``"random_walk"`` (each step ``speed += N(0,
      medium_sigma^2)``, clipped to [0.5, 2] x ``refraction_speed``, restarting at
      ``refraction_speed`` every episode), a schedule ``[(start_step, speed), ...]``
      (piecewise constant, counted in env steps over the env's life, starting at step 0), or a
      ``Medium`` instance (stepped every env step, never reset by the env).
    - ``medium_sigma=0.02``: the random walk's step std, in [0, 1].
    - ``points_to_win=20``: 1..1000.
    - ``opponent_speed=0.015``: the opponent paddle's top speed per step, in (0, 1].
    - ``opponent_noise=1.0``: std of the opponent's aim in paddle reaches, in [0, 10]; 0 aims
      dead centre.
    - ``max_episode_steps=20000``: truncation, an int >= 1 or None.
    - ``render_mode=None``: None or ``"rgb_array"`` (400 px wide, layer shaded, score).
    - ``aspect_ratio=0.75``: field height, in [0.25, 2] (the paper's window is 400x300).
    - ``ball_speed=0.025``: serve speed per step, in (0, 0.2].
    - ``max_ball_speed=0.04``: cap after paddle hits, in [ball_speed, 0.3].
    - ``paddle_speed=0.04``: the agent paddle's speed per step, in (0, 1].
    - ``paddle_height=0.12``: both paddles, in [0.02, aspect_ratio / 2].
    - ``max_bounce_angle=50.0``: degrees from the x axis for a hit on a paddle's end, in (0, 80].
    - ``hit_speedup=1.05``: speed factor per paddle hit, in [1, 2].

    ``info`` (reset and step): ``ball_pos`` (x, y), ``ball_vel`` (vx, vy) per step in field
    units, ``medium_speed`` (the layer's current speed ratio), ``score`` (agent, opponent).

    ## Version History

    - v0: first version.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        obs_type: str = DEFAULTS["obs_type"],
        frame_stack: int = DEFAULTS["frame_stack"],
        refraction_speed: float = DEFAULTS["refraction_speed"],
        layer: tuple[float, float] = DEFAULTS["layer"],
        medium: Any = DEFAULTS["medium"],
        medium_sigma: float = DEFAULTS["medium_sigma"],
        points_to_win: int = DEFAULTS["points_to_win"],
        opponent_speed: float = DEFAULTS["opponent_speed"],
        opponent_noise: float = DEFAULTS["opponent_noise"],
        max_episode_steps: int | None = DEFAULTS["max_episode_steps"],
        render_mode: str | None = DEFAULTS["render_mode"],
        aspect_ratio: float = DEFAULTS["aspect_ratio"],
        ball_speed: float = DEFAULTS["ball_speed"],
        max_ball_speed: float = DEFAULTS["max_ball_speed"],
        paddle_speed: float = DEFAULTS["paddle_speed"],
        paddle_height: float = DEFAULTS["paddle_height"],
        max_bounce_angle: float = DEFAULTS["max_bounce_angle"],
        hit_speedup: float = DEFAULTS["hit_speedup"],
    ) -> None:
        p = make_params(
            obs_type=obs_type,
            frame_stack=frame_stack,
            refraction_speed=refraction_speed,
            layer=layer,
            medium=medium,
            medium_sigma=medium_sigma,
            points_to_win=points_to_win,
            opponent_speed=opponent_speed,
            opponent_noise=opponent_noise,
            max_episode_steps=max_episode_steps,
            render_mode=render_mode,
            aspect_ratio=aspect_ratio,
            ball_speed=ball_speed,
            max_ball_speed=max_ball_speed,
            paddle_speed=paddle_speed,
            paddle_height=paddle_height,
            max_bounce_angle=max_bounce_angle,
            hit_speedup=hit_speedup,
        )
        self.params = p
        self.render_mode = p.render_mode
        self.geometry = g = Geometry.from_params(p)
        self._g = g.as_tuple()
        self.observation_space = observation_space_for(p)
        self.action_space = spaces.Discrete(3)
        self._pixels = p.obs_type == "pixels"
        self._positions = p.obs_type == "state-positions"
        self._history = np.zeros(POSITIONS_DIM * p.frame_stack, dtype=np.float32)
        self._layout = PixelLayout.from_geometry(g, p.paddle_height)
        self._dy = {NOOP: 0.0, UP: -p.paddle_speed, DOWN: p.paddle_speed}
        self._center = g.height / 2

        kind = p.medium_kind
        self._mkind = kind
        if kind == "random_walk":
            rs = p.refraction_speed
            self.medium = RandomWalkMedium(rs, p.medium_sigma, RANDOM_WALK_LOW * rs, RANDOM_WALK_HIGH * rs)
        elif kind == "schedule":
            self.medium = ScheduleMedium(p.medium)
        elif kind == "external":
            self.medium = p.medium
        else:
            self.medium = None
        self._speed = float(self.medium.speed) if self.medium is not None else p.refraction_speed

        self._zbuf: list[float] = []
        self._zptr = NORMAL_BLOCK
        self._chunk = np.zeros((0, OBS_SIZE, OBS_SIZE), dtype=np.uint8)
        self._fpos = 0
        self._bx = self._by = self._bvx = self._bvy = 0.0
        self._inside = False
        self._ly = self._ry = self._center
        self._aim = 0.0
        self._aimed = False
        self._score = (0, 0)
        self._steps = 0
        self._done = True

    # -- randomness -------------------------------------------------------------------------

    def _normal(self) -> float:
        """Next standard-normal draw of this game's stream (blocks from ``self.np_random``)."""
        if self._zptr >= NORMAL_BLOCK:
            self._zbuf = self.np_random.standard_normal(NORMAL_BLOCK).tolist()
            self._zptr = 0
        z = self._zbuf[self._zptr]
        self._zptr += 1
        return z

    # -- gymnasium API ----------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._zptr = NORMAL_BLOCK  # a new generator: drop draws from the old one
            if self._mkind == "schedule":
                self.medium.restart()
        if self._mkind == "random_walk":
            self.medium.reset()
        if self.medium is not None:
            self._speed = float(self.medium.speed)
        self._score = (0, 0)
        self._steps = 0
        self._done = False
        self._ly = self._ry = self._center
        self._serve()
        if self._pixels:
            if self._chunk.shape[0] != _CHUNK_FRAMES:
                self._chunk = np.zeros((_CHUNK_FRAMES, OBS_SIZE, OBS_SIZE), dtype=np.uint8)
            else:
                self._chunk[:] = 0
            s = self.params.frame_stack
            draw_frame(self._chunk[s - 1], self._bx, self._by, self._ly, self._ry, self._layout)
            self._chunk[: s - 1] = self._chunk[s - 1]
            self._fpos = s - 1
            obs = self._chunk[:s].copy()
        elif self._positions:
            self._history[:] = np.tile(self._positions_frame(), self.params.frame_stack)
            obs = self._history.copy()
        else:
            obs = self._state_obs()
        return obs, self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        dy = self._dy.get(action)
        if dy is None:
            raise ValueError(f"action={action!r} is not one of [0, 1, 2] (no-op, up, down)")
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        g = self._g
        reach = self.geometry.reach
        geo = self.geometry
        p = self.params
        # 1. paddles move (agent by the action, opponent by its script)
        ry = self._ry + dy
        ry = geo.paddle_lo if ry < geo.paddle_lo else (geo.paddle_hi if ry > geo.paddle_hi else ry)
        bx, by, bvx, bvy, inside = self._bx, self._by, self._bvx, self._bvy, self._inside
        target = by - self._aim * reach if bvx < 0.0 else self._center
        d = target - self._ly
        sp = p.opponent_speed
        d = -sp if d < -sp else (sp if d > sp else d)
        ly = self._ly + d
        ly = geo.paddle_lo if ly < geo.paddle_lo else (geo.paddle_hi if ly > geo.paddle_hi else ly)
        # 2. the medium steps; a ball inside the layer changes speed with it
        s = self._speed
        kind = self._mkind
        if kind != "static":
            if kind == "random_walk":
                m = self.medium
                s_new = m.advance(self._normal())
            else:
                s_new = float(self.medium.step(self.np_random))
            if inside and s_new != s:
                f = s_new / s
                bvx *= f
                bvy *= f
            s = self._speed = s_new
        # 3. the ball moves, events resolved at their exact times
        bx, by, bvx, bvy, inside, outcome, _ = advance_ball(bx, by, bvx, bvy, inside, s, ly, ry, g)
        self._ly, self._ry = ly, ry
        self._bx, self._by, self._bvx, self._bvy, self._inside = bx, by, bvx, bvy, inside
        # 4. points, episode end, next serve
        reward = 0.0
        terminated = False
        if outcome:
            a, o = self._score
            if outcome > 0:
                a += 1
                reward = 1.0
            else:
                o += 1
                reward = -1.0
            self._score = (a, o)
            terminated = a >= p.points_to_win or o >= p.points_to_win
            if not terminated:
                self._serve()
        # 5. the opponent draws its aim when the ball starts towards it
        if not terminated:
            if self._bvx < 0.0:
                if not self._aimed:
                    self._aim = p.opponent_noise * self._normal()
                    self._aimed = True
            else:
                self._aimed = False
        self._steps += 1
        truncated = not terminated and p.max_episode_steps is not None and self._steps >= p.max_episode_steps
        self._done = terminated or truncated
        if self._pixels:
            obs = self._push_frame()
        elif self._positions:
            obs = self._push_positions()
        else:
            obs = self._state_obs()
        info = {
            "ball_pos": (self._bx, self._by),
            "ball_vel": (self._bvx, self._bvy),
            "medium_speed": s,
            "score": self._score,
        }
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return render_rgb(
            self.geometry,
            self.params.paddle_height,
            self._bx,
            self._by,
            self._ly,
            self._ry,
            self._speed,
            self._score,
        )

    # -- internals --------------------------------------------------------------------------

    def _serve(self) -> None:
        """The opponent serves from its paddle towards the agent."""
        g = self.geometry
        x = g.left_contact
        inside = g.x0 < x < g.x1
        speed = self.params.ball_speed * (self._speed if inside else 1.0)
        self._bvx, self._bvy = serve_velocity(self._normal(), speed, g.max_angle)
        self._bx, self._by, self._inside = x, self._ly, inside
        self._aim = 0.0
        self._aimed = False

    def _push_frame(self) -> np.ndarray:
        """Draw the newest frame and return a copy of the last ``frame_stack`` frames.

        Frames live in a private chunk of ``_CHUNK_FRAMES`` zeroed frames: frame t is drawn once
        into a fresh (already zero) slot, so nothing is erased or shifted, and the observation is
        one contiguous copy of the last ``frame_stack`` slots. When the chunk is full its last
        ``frame_stack - 1`` frames move to the front and the rest is zeroed in one memset.
        Returning a copy (not a view) is what gymnasium's checker demands: no two observations
        may share memory, since users keep them (replay buffers); it also keeps the env's frames
        safe from writes into an obs.
        """
        pos = self._fpos + 1
        s = self.params.frame_stack
        if pos == _CHUNK_FRAMES:  # wrap: keep the last s - 1 frames, zero the rest (one memset)
            chunk = self._chunk
            chunk[: s - 1] = chunk[_CHUNK_FRAMES - s + 1 :]
            chunk[s - 1 :] = 0
            pos = s - 1
        lay = self._layout
        frame = self._chunk[pos]
        # draw_frame, inlined (one Python call less per step)
        bh, bw, ph, pw = lay.ball_h, lay.ball_w, lay.paddle_h, lay.paddle_w
        r = int((self._by - BALL_RADIUS) * lay.sy)
        r = 0 if r < 0 else (OBS_SIZE - bh if r > OBS_SIZE - bh else r)
        c = int((self._bx - BALL_RADIUS) * lay.sx)
        c = 0 if c < 0 else (OBS_SIZE - bw if c > OBS_SIZE - bw else c)
        pl = int((self._ly - lay.half_h) * lay.sy)
        pl = 0 if pl < 0 else (OBS_SIZE - ph if pl > OBS_SIZE - ph else pl)
        pr = int((self._ry - lay.half_h) * lay.sy)
        pr = 0 if pr < 0 else (OBS_SIZE - ph if pr > OBS_SIZE - ph else pr)
        frame[pl : pl + ph, lay.left_col : lay.left_col + pw] = PADDLE_VALUE
        frame[pr : pr + ph, lay.right_col : lay.right_col + pw] = PADDLE_VALUE
        frame[r : r + bh, c : c + bw] = BALL_VALUE
        self._fpos = pos
        return self._chunk[pos - s + 1 : pos + 1].copy()

    def _positions_frame(self) -> np.ndarray:
        frame = positions_vector(self._bx, self._by, self._ry, self._ly, self.geometry)
        return np.array(frame, dtype=np.float32)

    def _push_positions(self) -> np.ndarray:
        """Shift the positions history by one frame, append the newest, return a copy."""
        h = self._history
        h[:-POSITIONS_DIM] = h[POSITIONS_DIM:]
        h[-POSITIONS_DIM:] = self._positions_frame()
        return h.copy()

    def _state_obs(self) -> np.ndarray:
        return np.array(
            state_vector(self._bx, self._by, self._bvx, self._bvy, self._ry, self._ly, self.geometry),
            dtype=np.float32,
        )

    def _info(self) -> dict[str, Any]:
        return {
            "ball_pos": (self._bx, self._by),
            "ball_vel": (self._bvx, self._bvy),
            "medium_speed": self._speed,
            "score": self._score,
        }
