"""Gymnasium vector env over one batched :class:`~shoal.env.core.PursuitEnv`.

Vectorised single-agent libraries (Gymnasium's vector API, and through it CleanRL-style
loops; SB3-style training with parameter sharing) see a batch of independent sub-envs. The
PettingZoo route gives them one core copy per sub-env (SuperSuit's
``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1``, each copy stepped in Python);
this class gives them the same view of **one** batched core: every pursuer of every env is
one sub-env (parameter sharing, as SuperSuit's per-agent vector env), so ``num_envs`` sub-envs
are ``num_envs / P`` core envs of P pursuers stepped in one call. User documentation:
docs/environment.md, "Vector env".

Layout: sub-env ``k`` is pursuer ``k % P`` of core env ``k // P``.

* ``single_observation_space``: the pursuer's ``Box(float32, (D,))`` with per-component bounds
  (:mod:`shoal.env.bounds`, the PettingZoo adapter's); ``single_action_space``: ``Discrete(n)``
  (``actions="discrete"``) or ``Box(-1, 1, (2,), float32)``.
* ``step(actions [K] or [K, 2])`` returns observations ``[K, D]`` float32, rewards ``[K]``
  float32 (each pursuer's own), terminations / truncations ``[K]`` bool (a core env's P
  sub-envs end together: capture terminates, ``max_steps`` truncates).
* Autoreset: ``AutoresetMode.SAME_STEP`` (the core resets a finished env inside ``step``):
  the returned observations of a finished sub-env are its next episode's first; its last ones
  are in ``infos["final_obs"]`` (an object array, set where ``infos["_final_obs"]``), and
  ``infos["final_info"]`` holds ``episode_captured`` / ``episode_steps`` for them, as
  Gymnasium's own ``SyncVectorEnv`` reports a same-step reset.
* Every step's infos hold ``captured`` [K] bool and ``steps`` [K] int (each with its ``_``
  mask, all True).
* The evader is played inside the core by ``evader`` (a scripted evader, a shipped or learned
  one, a pool, as :func:`shoal.make.make_env` accepts).
* Seeding: ``reset(seed=s)`` reseeds the whole batch (spawns, motion noise, the evader's
  draws); one int seeds it (a list of seeds per sub-env is refused: the batch has one set of
  random streams). ``reset(options={"reset_mask": m})`` restarts only the masked sub-envs'
  episodes (the P sub-envs of a core env together). The first unseeded reset uses the
  constructor's ``seed`` (None: fresh entropy); later unseeded resets continue the streams.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from shoal.env.bounds import observation_bounds
from shoal.env.core import Policy, PursuitEnv
from shoal.make import make_env

__all__ = ["PursuitVectorEnv", "vector_env"]


class PursuitVectorEnv(VectorEnv):
    """The pursuers of a batched core as ``core.num_envs * P`` Gymnasium sub-envs."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, core: PursuitEnv, seed: int | None = None) -> None:
        if core.policies.get("evader") is None:
            raise ValueError(
                "the vector env learns the pursuers; the evader must be played by the core "
                "(make the core with evader=<name, pool or run>, not 'agent')"
            )
        if core.policies.get("pursuer") is not None:
            raise ValueError("the core plays the pursuers itself; make it with pursuers unset")
        self.core = core
        self.P = core.n_pursuers
        self.num_envs = core.num_envs * self.P
        team = core.team("pursuer")
        low, high = observation_bounds(team.obs_kind, team.n_slots, tuple(core.cfg.pool))
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        if core.discrete:
            self.single_action_space: spaces.Space = spaces.Discrete(core.model.n_discrete)
        else:
            self.single_action_space = spaces.Box(-1.0, 1.0, (core.model.action_dim,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._seed = seed
        self._first_reset = True
        self._started = False

    # -- conversion -------------------------------------------------------------------------

    def _obs(self, obs: dict[str, torch.Tensor]) -> np.ndarray:
        return obs["pursuer"].reshape(self.num_envs, -1).cpu().numpy().astype(np.float32)

    def _per_agent(self, x: torch.Tensor) -> np.ndarray:
        """[E] -> [E * P] (each env's value for each of its pursuers)."""
        return x.repeat_interleave(self.P).cpu().numpy()

    def _actions(self, actions: Any) -> torch.Tensor:
        a = np.asarray(actions)
        E, P = self.core.num_envs, self.P
        if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"actions must be numbers, got an array of {a.dtype}")
        if self.core.discrete:
            if a.shape not in ((self.num_envs,), (self.num_envs, 1)):
                raise ValueError(
                    f"actions of shape {a.shape}; expected ({self.num_envs},) action indices"
                )
            if not np.issubdtype(a.dtype, np.integer):
                if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
                    raise ValueError("discrete actions must be whole numbers")
            n = self.single_action_space.n
            if a.size and (a.min() < 0 or a.max() >= n):
                raise ValueError(f"discrete actions must lie in [0, {n - 1}]")
            return torch.as_tensor(a.astype(np.int64).reshape(E, P), device=self.core.device)
        A = self.core.model.action_dim
        if a.shape != (self.num_envs, A):
            raise ValueError(f"actions of shape {a.shape}; expected ({self.num_envs}, {A})")
        if not np.all(np.isfinite(a)):
            raise ValueError("continuous actions must be finite")
        t = torch.as_tensor(a, dtype=torch.float32, device=self.core.device)
        return t.reshape(E, P, A)

    # -- the vector API ---------------------------------------------------------------------

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env, or those of ``options["reset_mask"]`` ([K] bool; a core env's
        P sub-envs all or none): observations [K, D] and infos ({})."""
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(
                f"unknown reset option(s) {', '.join(map(repr, options))}; the vector env takes "
                "'reset_mask'"
            )
        if mask is not None:
            return self._reset_some(mask, seed)
        if isinstance(seed, list | tuple):
            if len(seed) != self.num_envs:
                raise ValueError(f"{len(seed)} seeds for {self.num_envs} sub-envs")
            if len({s for s in seed}) != 1:
                raise ValueError(
                    "one seed seeds the whole batch (it shares one set of random streams); "
                    "pass seed=<int>"
                )
            seed = seed[0]
        if seed is None and self._first_reset:
            seed = self._seed if self._seed is not None else int(np.random.SeedSequence().entropy)
            seed %= 2**63
        self._first_reset = False
        obs, _ = self.core.reset(seed=seed)
        self._started = True
        return self._obs(obs), {}

    def _reset_some(self, mask: Any, seed: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """The partial reset of :meth:`reset` (Gymnasium's ``reset_mask``)."""
        m = np.asarray(mask)
        if m.dtype != np.bool_ or m.shape != (self.num_envs,):
            raise ValueError(
                f"reset_mask: expected a bool array of shape ({self.num_envs},), got "
                f"{m.dtype} {m.shape}"
            )
        rows = m.reshape(self.core.num_envs, self.P)
        if not (rows == rows[:, :1]).all():
            bad = int(np.flatnonzero((rows != rows[:, :1]).any(1))[0])
            raise ValueError(
                f"reset_mask: the {self.P} sub-envs of core env {bad} (sub-envs "
                f"{bad * self.P}..{bad * self.P + self.P - 1}) share one episode; mask all or none"
            )
        if seed is not None:
            raise ValueError("a seed reseeds the whole batch; it cannot go with a reset_mask")
        if not self._started:
            raise RuntimeError("call reset() before a partial reset")
        obs, _ = self.core.reset(mask=torch.as_tensor(rows[:, 0], device=self.core.device))
        return self._obs(obs), {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One decision step of every sub-env (see the module docstring for the returns)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        obs, rewards, term, trunc, info = self.core.step(self._actions(actions))
        K = self.num_envs
        out = self._obs(obs)
        terminated, truncated = self._per_agent(term), self._per_agent(trunc)
        infos: dict[str, Any] = {
            "captured": self._per_agent(info["captured"]),
            "_captured": np.ones(K, bool),
            "steps": self._per_agent(info["steps"]),
            "_steps": np.ones(K, bool),
        }
        done = terminated | truncated
        if done.any():
            final = self._obs(info["final_observation"])
            final_obs = np.empty(K, dtype=object)
            for k in np.flatnonzero(done):  # only the sub-envs that ended (a few per step)
                final_obs[k] = final[k]
            infos["final_obs"], infos["_final_obs"] = final_obs, done
            infos["final_info"] = {
                "episode_captured": terminated.copy(),
                "_episode_captured": done,
                "episode_steps": np.where(done, infos["steps"], 0),
                "_episode_steps": done,
            }
            infos["_final_info"] = done
        r = rewards[:, : self.P].reshape(K).cpu().numpy().astype(np.float32)
        return out, r, terminated, truncated, infos

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release (one in-process core)."""


def vector_env(
    scenario: str = "p2",
    num_envs: int = 8,
    evader: str | Policy | list[str] | dict[str, float] = "flee",
    seed: int | None = None,
    device: str | torch.device = "cpu",
    **overrides: Any,
) -> PursuitVectorEnv:
    """A Gymnasium vector env of ``num_envs`` core envs (``num_envs * P`` sub-envs, one per
    pursuer) for ``scenario``; ``evader`` plays inside the core; ``overrides`` are scenario
    fields (e.g. ``actions="discrete"``), validated by :func:`shoal.make.make_env`."""
    if evader == "agent":
        raise ValueError("the vector env learns the pursuers; name the evader that plays them")
    core = make_env(scenario, num_envs=num_envs, evader=evader, device=device, **overrides)
    return PursuitVectorEnv(core, seed=seed)
