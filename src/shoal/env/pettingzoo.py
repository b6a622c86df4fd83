"""PettingZoo ``ParallelEnv`` adapter over one :class:`~shoal.env.core.PursuitEnv`.

The adapter wraps a core env with ``num_envs=1`` and translates between PettingZoo's per-agent
dicts of numpy values and the core's batch-first torch tensors [1, agents, ...]. User
documentation: docs/environment.md, "PettingZoo adapter".

Agents
------
``pursuer_0`` .. ``pursuer_{P-1}`` (core indices 0..P-1) and, with ``evader="agent"``,
``evader_0`` (core index P). Otherwise the evader is played by the named scripted evader
(``"flee"``, ``"sampling"``, ``"random"``, ``"stationary"``, ... as accepted by
:func:`shoal.make.make_env`) or by a callable from evader observations [E, 1, De] to
evader actions ([E, 1, 2] continuous, [E, 1] discrete).

Spaces
------
* observation: ``Box(float32, (D,))`` with D = ``core.obs_dim(team)`` and per-component bounds
  (:mod:`shoal.env.bounds`): positions within the pool's half-extents, robot-frame offsets
  and distances within the pool diagonal, cos/sin in [-1, 1], visible flags and slot masks in
  [0, 1], headings and bearings in [-pi, pi].
* action: continuous ``Box(-1, 1, (2,), float32)`` (mapped onto the model's command box by the
  core); discrete (scenario override ``actions="discrete"``) ``Discrete(model.n_discrete)``.
* state: ``Box(float32, (4N,))``: (x m, y m, cos psi, sin psi) of every robot.

Episodes
--------
``step`` returns (obs, rewards, terminations, truncations, infos), one entry per live agent.
Every agent's info holds ``pose`` = [x m, y m, psi rad] (np.float32, shape (3,)) after the
step, ``captured`` (bool: some pursuer is within the capture radius), ``left_pool`` (bool: this
robot's move would have left the pool) and ``steps`` (decisions so far in the episode); the
final step's infos also hold the episode's outcome, ``episode_captured`` (bool) and
``episode_steps`` (int), and ``TimeLimit.truncated`` (bool: the episode ran out of
``max_steps`` without a capture; Stable-Baselines3 reads it, through SuperSuit's vector envs,
to bootstrap such an end from its value function instead of treating it as terminal).
Reset infos hold only ``spawn_pose`` (the pose the episode starts from), never a step key:
wrappers that merge the reset infos of an auto-reset over the final step's infos (SuperSuit's
vector envs do) keep the outcome.
All agents end together (capture terminates, ``max_steps`` truncates); after that step
``agents`` is ``[]`` and the returned observations are the episode's last ones (not the core's
auto-reset ones). ``state()`` then still reports the last state until the next ``reset``.

Seeding
-------
``reset(seed=s)`` reseeds the core (spawns, motion noise, the scripted evader), so equal seeds
give equal trajectories under equal actions. The first ``reset()`` without a seed uses the
``seed`` given to :func:`parallel_env` or, if that is None, fresh entropy (as Gymnasium and
PettingZoo do for ``seed=None``: two copies of the env, or two runs of a script, play
different episodes); later unseeded resets continue the random streams. ``last_seed`` is the
seed of the latest seeded reset, drawn or given, to replay it.

The constructor's seed starts a seed sequence (:class:`numpy.random.SeedSequence`), not one
state: every copy of the env (pickled or deep-copied, as SuperSuit's ``concat_vec_envs_v1``
and Gymnasium's vector envs make one per slot) takes the next child of its original's
sequence, and its next unseeded reset is seeded from that child. So the k-th copy of
``parallel_env(seed=0)`` plays its own episodes, the same ones on every run, and a vector
env reset with ``seed=s`` (each slot then gets its own seed) repeats exactly.

Rendering
---------
``render_mode="rgb_array"``: ``render()`` returns the current frame, RGB [H, W, 3] uint8 (the
pool, the fish at their poses, the episode's trails so far; after the last step, the final
poses), drawn by :class:`shoal.viz.drawing.FrameRenderer` (the project's own drawing, also
``shoal.viz.render_frame``). ``render_mode="human"`` shows the frames in a window, one per
``reset`` and ``step``; it is listed in ``metadata["render_modes"]`` only where a display
exists. ``render_mode=None`` (the default): ``render()`` returns None.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from shoal.display import display_available
from shoal.env.bounds import observation_bounds, state_bounds
from shoal.env.core import Policy, PursuitEnv
from shoal.make import make_env

__all__ = ["RENDER_MODES", "ShoalParallelEnv", "parallel_env"]

# what render() can do here: frames always, a window only where there is a display
RENDER_MODES = ["rgb_array", *(["human"] if display_available() else [])]


def _np32(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy().astype(np.float32, copy=True)


class ShoalParallelEnv(ParallelEnv):
    """PettingZoo parallel API over a single :class:`PursuitEnv`; see the module docstring."""

    metadata = {
        "name": "shoal_pursuit_v1",
        "render_modes": RENDER_MODES,
        "is_parallelizable": True,
        "render_fps": 2,  # the default scenario's decisions per second; per env: 1 / dt
    }

    def __init__(
        self, core: PursuitEnv, seed: int | None = None, render_mode: str | None = None
    ) -> None:
        if core.num_envs != 1:
            raise ValueError(f"the PettingZoo adapter wraps one env, got num_envs={core.num_envs}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            why = " (no display found)" if render_mode == "human" else ""
            raise ValueError(
                f"render_mode {render_mode!r} is not available here{why}; choose one of "
                f"{RENDER_MODES} or None"
            )
        self.core = core
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / core.cfg.dt}
        self._seed = seed
        self._seeds = np.random.SeedSequence(seed)  # copies draw their seeds from it
        self._first_reset = True
        self.last_seed: int | None = None
        self._renderer: Any = None  # a shoal.viz.drawing.FrameRenderer once render() draws
        self._window: Any = None  # its Window (render_mode="human")
        self._trail: list[np.ndarray] = []  # positions [N, 2] of the episode so far
        self._frame_pose = np.zeros((core.n_agents, 3), np.float32)  # what render() draws
        self._frame_steps = 0
        self._outcome = ""
        P = core.n_pursuers
        self._pursuers = [f"pursuer_{i}" for i in range(P)]
        self.controls_evader = core.controls_evader
        self.possible_agents = self._pursuers + (["evader_0"] if self.controls_evader else [])
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}  # core agent index

        pool = tuple(core.cfg.pool)

        def obs_box(team: str) -> spaces.Box:
            t = core.team(team)
            low, high = observation_bounds(t.obs_kind, t.n_slots, pool)
            return spaces.Box(low, high, dtype=np.float32)

        def act_space() -> spaces.Space:
            if core.discrete:
                return spaces.Discrete(core.model.n_discrete)
            return spaces.Box(-1.0, 1.0, (core.model.action_dim,), np.float32)

        self.observation_spaces = {
            a: obs_box("evader" if a == "evader_0" else "pursuer") for a in self.possible_agents
        }
        self.action_spaces = {a: act_space() for a in self.possible_agents}
        low, high = state_bounds(core.n_agents, pool)
        self.state_space = spaces.Box(low, high, dtype=np.float32)
        self._state: np.ndarray | None = None

    # -- spaces -----------------------------------------------------------------------------

    def observation_space(self, agent: str) -> spaces.Space:
        """``agent``'s observation space: ``Box(float32, (D,))``."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """``agent``'s action space: ``Box(-1, 1, (2,))`` or ``Discrete(model.n_discrete)``."""
        return self.action_spaces[agent]

    # -- conversion -------------------------------------------------------------------------

    def _obs_dict(self, obs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        p = _np32(obs["pursuer"][0])  # [P, Dp]
        out = {a: p[i] for i, a in enumerate(self._pursuers)}
        if self.controls_evader:
            out["evader_0"] = _np32(obs["evader"][0, 0])
        return out

    def _infos(
        self,
        pose_np: np.ndarray,
        captured: bool,
        left: torch.Tensor,
        steps: int,
        done: bool,
        time_limit: bool,
    ) -> dict:
        """Step infos per agent; the final step's also carry the episode's outcome and
        ``TimeLimit.truncated`` (``time_limit``: ended by ``max_steps``, not by a capture)."""
        left_np = left[0].cpu().numpy()
        out = {}
        for a, i in self._index.items():
            info = {
                "pose": pose_np[i].copy(),
                "captured": captured,
                "left_pool": bool(left_np[i]),
                "steps": steps,
            }
            if done:
                info["episode_captured"] = captured
                info["episode_steps"] = steps
                # the key SB3 reads to bootstrap a time-limit end from the value function
                info["TimeLimit.truncated"] = time_limit
            out[a] = info
        return out

    def _action(self, agent: str, a: Any) -> np.ndarray | int:
        """One agent's action -> np array (2,) float32 (continuous) or int (discrete)."""
        if self.core.discrete:
            arr = np.asarray(a)
            n = self.core.model.n_discrete
            if arr.size != 1 or not np.issubdtype(arr.dtype, np.integer):
                whole = arr.size == 1 and np.issubdtype(arr.dtype, np.floating)
                if whole and np.isfinite(arr).all() and arr == arr.round():
                    arr = arr.astype(np.int64)
                else:
                    raise ValueError(f"{agent}: discrete action must be one integer, got {a!r}")
            k = int(arr.reshape(()))
            if not 0 <= k < n:
                raise ValueError(f"{agent}: discrete action {k} outside [0, {n})")
            return k
        raw = np.asarray(a)
        if raw.dtype == np.bool_ or not np.issubdtype(raw.dtype, np.number):
            raise ValueError(f"{agent}: action must be numbers, got {a!r}")
        arr = raw.astype(np.float32)
        want = self.action_spaces[agent].shape
        if arr.shape != want:
            raise ValueError(f"{agent}: action must have shape {want}, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{agent}: action is not finite: {arr}")
        return arr

    # -- API --------------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        """The state a copy is made of (pickle, ``copy.deepcopy``): this env's, except that
        the copy's next unseeded reset is seeded from the next child of this env's seed
        sequence, so copies made by a vectoriser draw distinct, reproducible streams."""
        state = self.__dict__.copy()
        child = self._seeds.spawn(1)[0]
        state["_seeds"] = child
        state["_seed"] = int(child.generate_state(1, np.uint32)[0])
        state["_first_reset"] = True
        return state

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode. Returns (observations {agent: [D] float32}, infos {agent: dict}).

        The infos hold ``spawn_pose`` [x m, y m, psi rad] per agent. ``seed``: see the module
        docstring (None on the first reset: the constructor's seed, else fresh entropy).
        """
        if seed is None and self._first_reset:
            seed = self._seed
            if seed is None:
                seed = int(np.random.SeedSequence().entropy)  # fresh entropy, as gymnasium
        self._first_reset = False
        if seed is not None:
            self.last_seed = seed
        obs, info = self.core.reset(seed=seed)
        self.agents = list(self.possible_agents)
        self._state = None
        pose_np = _np32(info["pose"][0])  # [N, 3]
        if self.render_mode is not None:
            self._trail = [pose_np[:, :2]]
            self._outcome = ""
            self._frame_pose = pose_np
            self._frame_steps = 0
        infos = {a: {"spawn_pose": pose_np[i].copy()} for a, i in self._index.items()}
        if self.render_mode == "human":
            self.render()
        return self._obs_dict(obs), infos

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict],
    ]:
        """Advance one decision step (dt s) with one action per live agent.

        Returns (obs {agent: [D] float32}, rewards {agent: float}, terminations {agent: bool},
        truncations {agent: bool}, infos {agent: dict}).
        """
        if not self.agents:
            raise RuntimeError("no live agents: call reset() before step()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for agent(s): {', '.join(missing)}")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(
                f"actions for unknown agent(s): {', '.join(map(str, unknown))}; "
                f"agents are {', '.join(self.possible_agents)}"
            )
        acts = [self._action(a, actions[a]) for a in self._pursuers]
        dtype = torch.long if self.core.discrete else torch.float32
        dev = self.core.device
        a_p = torch.as_tensor(np.stack(acts), dtype=dtype, device=dev)[None]  # [1, P, ...]
        if self.controls_evader:
            a_e = torch.as_tensor(
                np.asarray(self._action("evader_0", actions["evader_0"])), dtype=dtype, device=dev
            )
            core_actions: Any = {"pursuer": a_p, "evader": a_e.reshape(1, 1, *a_e.shape)}
        else:
            core_actions = a_p

        obs, rew, term, trunc, info = self.core.step(core_actions)
        terminated, truncated = bool(term[0]), bool(trunc[0])
        if terminated or truncated:
            obs = info["final_observation"]  # the core already auto-reset this env
            self._state = _np32(info["final_state"][0])
        rew_np = rew[0].detach().cpu().numpy()
        agents = self.agents
        out_obs = {a: o for a, o in self._obs_dict(obs).items() if a in agents}
        rewards = {a: float(rew_np[self._index[a]]) for a in agents}
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        done = terminated or truncated
        pose_np = _np32(info["pose"][0])  # [N, 3], after the move (before any auto-reset)
        captured, steps = bool(info["captured"][0]), int(info["steps"][0])
        all_infos = self._infos(
            pose_np, captured, info["left_pool"], steps, done, truncated and not terminated
        )
        infos = {a: all_infos[a] for a in agents}
        if done:
            self.agents = []
        if self.render_mode is not None:
            self._trail.append(pose_np[:, :2])
            self._frame_pose, self._frame_steps = pose_np, steps
            if done:
                self._outcome = "captured" if captured else "not captured"
            if self.render_mode == "human":
                self.render()
        return out_obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state [4N] float32 (x m, y m, cos psi, sin psi per robot)."""
        if self._state is not None:  # the episode ended: its last state
            return self._state
        return _np32(self.core.state()[0])

    def render(self) -> np.ndarray | None:
        """The current frame: RGB [H, W, 3] uint8 (``rgb_array``), shown in a window and None
        (``human``), or None (no ``render_mode``). Before the first reset: None."""
        if self.render_mode is None or self._first_reset:
            return None
        from shoal.viz.drawing import FrameRenderer, Window  # noqa: PLC0415 (drawing on demand)

        if self._renderer is None:
            c = self.core.cfg
            self._renderer = FrameRenderer(
                self.core.n_pursuers, self.core.n_agents, tuple(c.pool), c.capture_radius
            )
        k = self._frame_steps
        text = f"step {k:3d}/{self.core.cfg.max_steps}   t = {k * self.core.cfg.dt:5.1f} s"
        if self._outcome:
            text += f"   {self._outcome}"
        frame = self._renderer(
            self._frame_pose,
            trail=np.stack(self._trail),
            text=text,
            captured=self._outcome == "captured",
        )
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            self._window = Window(self.metadata["name"])
        self._window.show(frame)
        return None

    def close(self) -> None:
        """Close the render window, if one is open."""
        if self._window is not None:
            self._window.close()
            self._window = None


def parallel_env(
    scenario: str = "p2",
    evader: str | Policy = "flee",
    seed: int | None = None,
    render_mode: str | None = None,
    **overrides: Any,
) -> ShoalParallelEnv:
    """A PettingZoo ``ParallelEnv`` for ``scenario`` (``p1``, ``p2``, a YAML path or a config).

    ``evader``: a scripted evader's name, a callable (evader observations [E, 1, De] ->
    actions), or ``"agent"`` to make ``evader_0`` a PettingZoo agent. ``seed`` seeds the first
    ``reset()`` if that is given none (None: fresh entropy). ``render_mode``: None,
    ``"rgb_array"`` or, where a display exists, ``"human"`` (``metadata["render_modes"]``).
    ``overrides`` are scenario fields (e.g. ``max_steps=50``, ``actions="discrete"``),
    validated by :func:`shoal.make.make_env`.
    """
    if "num_envs" in overrides:  # not a scenario field: say what to use instead
        raise ValueError(
            f"parallel_env(num_envs={overrides['num_envs']!r}): the PettingZoo adapter is one "
            "env; for a batch of envs use shoal.make_env(scenario, num_envs=...)"
        )
    core = make_env(scenario, num_envs=1, evader=evader, **overrides)
    return ShoalParallelEnv(core, seed=seed, render_mode=render_mode)
