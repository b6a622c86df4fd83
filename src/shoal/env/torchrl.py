"""A native batched TorchRL ``EnvBase`` over :class:`~shoal.env.core.PursuitEnv` (optional).

Needs the ``torchrl`` extra (``pip install 'shoal[torchrl]'``); importing this module without
it raises an ImportError that says so. Like VMAS's ``VmasEnv``, one env object steps all E
environments of the batched core as torch tensors: no per-env Python.

``make_torchrl_env("p2", num_envs=256, device="cpu", evader="flee")``

Groups
------
One group per team the caller plays (the core's ``external_teams``, pursuers first):
``pursuer`` (agents ``pursuer_0 .. pursuer_{P-1}``) and, with ``evader="agent"``, ``evader``
(agent ``evader_0``). A team that a scripted or learned policy plays (``evader="flee"``, the
default; ``pursuers="voronoi"``) is part of the env and has no group. ``env.group_map`` maps
group names to agent names (as TorchRL's multi-agent envs do); ``env.n_agents`` is the number
of agents the caller plays, over all groups (``VmasEnv.n_agents``, as TorchRL's multi-agent
tutorials read it), and ``env.n_agents_of(group)`` one group's.

Keys and specs (batch size [E]; n agents in the group, N robots in all)
---------------------------------------------------------------------
* ``(group, "observation")`` [E, n, D] float32: ``Bounded``, per component
  (:mod:`shoal.env.bounds`: positions in the pool, distances within its diagonal, cos/sin,
  flags, angles).
* ``(group, "action")``: [E, n, 2] float32 ``Bounded(-1, 1)``, or with ``actions="discrete"``
  [E, n] int64 ``Categorical`` over the model's grid.
* ``(group, "reward")`` [E, n, 1] float32: ``Unbounded``, the core's rewards of those agents.
* ``(group, "done" | "terminated" | "truncated")`` [E, n, 1] bool: per agent (all agents of
  an env end together), and ``"done"``, ``"terminated"``, ``"truncated"`` [E, 1] bool at the
  root.
* ``"state"`` [E, 4N] float32: ``Bounded``, (x m, y m, cos psi, sin psi) of every robot, for
  centralized critics.

terminated = capture, truncated = ``max_steps`` without capture (never both).

Episodes and auto-reset
-----------------------
``step`` returns, for envs that finished, their true last observation and state (TorchRL's
convention: ``("next", ...)`` holds the terminal data). The core has already spawned their
next episodes inside its step; the ``reset`` that TorchRL then sends for them (a partial
``"_reset"`` mask from ``step_and_maybe_reset``, a collector or ``rollout``) hands those new
first observations over without stepping or spawning again. ``reset()`` without a mask (or
with every env masked, where not every env is pending) resets every env. A partial reset of an
env that has not just finished is refused (the core spawns only whole batches or the envs that
finished).

Seeding: the first full reset uses the ``seed`` given to :func:`make_torchrl_env` or
``set_seed``, else fresh entropy; later resets continue the random streams, unless
``set_seed(s)`` was called since (then the next full reset reseeds with ``s``).

Tensors: observations, rewards and the state are the core's own tensors (views where a group
is a slice of the agent axis), never copied; only the small per-agent done flags are
materialised (an expanded view could not be written in place by TorchRL's reset merge).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

try:
    from tensordict import TensorDict, TensorDictBase
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase
except ImportError as exc:  # the optional extra
    raise ImportError(
        f"shoal.env.torchrl needs TorchRL ({exc}); install it with pip install 'shoal[torchrl]'"
    ) from exc

from shoal.env.bounds import observation_bounds, state_bounds
from shoal.env.core import PursuitEnv
from shoal.make import PolicySpec, make_env

__all__ = ["ShoalTorchRLEnv", "make_torchrl_env"]


class ShoalTorchRLEnv(EnvBase):
    """TorchRL ``EnvBase`` over a batched :class:`PursuitEnv`; see the module docstring."""

    def __init__(self, core: PursuitEnv, seed: int | None = None) -> None:
        super().__init__(device=core.device, batch_size=torch.Size([core.num_envs]))
        groups = list(core.external_teams)
        if not groups:
            raise ValueError("the env plays both teams itself: leave at least one to the learner")
        self.core = core
        self.groups = groups
        self.group_map = {
            g: [f"{g}_{i}" for i in range(core.team(g).n_agents)] for g in self.groups
        }
        self.n_agents = sum(len(names) for names in self.group_map.values())
        self._next_seed = seed
        self._first_reset = True
        self.last_seed: int | None = None
        # envs the core auto-reset in the last step, whose new episode the next reset hands over
        self._pending = torch.zeros(core.num_envs, dtype=torch.bool, device=core.device)
        self._make_specs()

    # -- specs ------------------------------------------------------------------------------

    def n_agents_of(self, group: str) -> int:
        """The number of agents in ``group`` (KeyError naming the groups for another name)."""
        if group not in self.group_map:
            raise KeyError(f"no group {group!r}; this env's groups: {', '.join(self.groups)}")
        return len(self.group_map[group])

    def _make_specs(self) -> None:
        core, E, dev = self.core, self.core.num_envs, self.core.device
        pool = tuple(core.cfg.pool)
        obs, act, rew, done = {}, {}, {}, {}
        for g in self.groups:
            t = core.team(g)
            n = t.n_agents
            low, high = (
                torch.as_tensor(b, device=dev).expand(E, n, t.obs_dim)
                for b in observation_bounds(t.obs_kind, t.n_slots, pool)
            )
            obs[g] = Composite(
                observation=Bounded(low, high, (E, n, t.obs_dim), dev, torch.float32),
                shape=(E, n),
            )
            if t.discrete:
                a = Categorical(t.n_actions, (E, n), dev, torch.int64)
            else:
                a = Bounded(-1.0, 1.0, (E, n, t.n_actions), dev, torch.float32)
            act[g] = Composite(action=a, shape=(E, n))
            rew[g] = Composite(reward=Unbounded((E, n, 1), dev, torch.float32), shape=(E, n))
            done[g] = Composite(**_flags((E, n, 1), dev), shape=(E, n))
        s_low, s_high = (
            torch.as_tensor(b, device=dev).expand(E, core.state_dim)
            for b in state_bounds(core.n_agents, pool)
        )
        state = Bounded(s_low, s_high, (E, core.state_dim), dev, torch.float32)
        self.full_observation_spec = Composite(**obs, state=state, shape=(E,), device=dev)
        self.full_action_spec = Composite(**act, shape=(E,), device=dev)
        self.full_reward_spec = Composite(**rew, shape=(E,), device=dev)
        self.full_done_spec = Composite(**done, **_flags((E, 1), dev), shape=(E,), device=dev)

    # -- EnvBase ----------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        """Seed the next full reset with ``seed`` (None: no change)."""
        if seed is not None:
            self._next_seed = int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        core = self.core
        if mask is None or (bool(mask.all()) and not bool(self._pending.all())):
            seed = self._next_seed
            if seed is None and self._first_reset:
                seed = int(np.random.SeedSequence().entropy)  # fresh entropy, as gymnasium
            self._next_seed = None
            self._first_reset = False
            if seed is not None:
                self.last_seed = seed
            obs, _ = core.reset(seed=seed)
            self._pending.zero_()
        else:
            stale = mask & ~self._pending
            if bool(stale.any()):
                e = int(stale.nonzero()[0, 0])
                raise ValueError(
                    f"partial reset of env slot {e}, whose episode has not just ended: the "
                    "core resets every env (reset() without '_reset') or the envs that "
                    "finished in the last step"
                )
            self._pending &= ~mask
            obs = core.observations()
        return self._pack(obs, core.state(), None, None, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = {g: tensordict.get((g, "action")) for g in self.groups}
        obs, rew, term, trunc, info = self.core.step(actions)
        done = term | trunc
        self._pending = done
        if "final_observation" in info:  # some envs finished: their terminal data
            obs, state = info["final_observation"], info["final_state"]
        else:
            state = self.core.state()
        return self._pack(obs, state, rew, term, trunc)

    # -- helpers ----------------------------------------------------------------------------

    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor | None:
        """[E] bool: the envs a ``"_reset"`` entry (root or per group) asks for; None: all."""
        if tensordict is None:
            return None
        mask = None
        for key in ["_reset", *((g, "_reset") for g in self.groups)]:
            r = tensordict.get(key, None)
            if r is not None:
                r = r.reshape(self.core.num_envs, -1).any(-1)
                mask = r if mask is None else mask | r
        return mask

    def _pack(
        self,
        obs: dict[str, torch.Tensor],
        state: torch.Tensor,
        rew: torch.Tensor | None,
        term: torch.Tensor | None,
        trunc: torch.Tensor | None,
    ) -> TensorDictBase:
        """The output TensorDict [E]; rew/term/trunc None for a reset (not done, no reward)."""
        E, dev = self.core.num_envs, self.core.device
        if term is None:
            term = trunc = torch.zeros(E, dtype=torch.bool, device=dev)
        done = term | trunc
        out: dict[str, Any] = {
            "state": state,
            "done": done[:, None],
            "terminated": term[:, None],
            "truncated": trunc[:, None],
        }
        for g in self.groups:
            t = self.core.team(g)
            n = t.n_agents
            group: dict[str, torch.Tensor] = {"observation": obs[g]}
            if rew is not None:
                group["reward"] = rew[:, t.agents, None]  # a view of the core's rewards
            for name, flag in (("done", done), ("terminated", term), ("truncated", trunc)):
                group[name] = flag[:, None, None].expand(E, n, 1).clone()
            out[g] = TensorDict(group, batch_size=(E, n), device=dev)
        return TensorDict(out, batch_size=(E,), device=dev)


def _flags(shape: tuple[int, ...], device: torch.device) -> dict[str, Categorical]:
    """done / terminated / truncated specs of ``shape`` (bool)."""
    return {
        k: Categorical(2, shape, device, torch.bool) for k in ("done", "terminated", "truncated")
    }


def make_torchrl_env(
    scenario: str = "p2",
    num_envs: int = 256,
    device: str | torch.device = "cpu",
    evader: PolicySpec = "flee",
    pursuers: PolicySpec = None,
    seed: int | None = None,
    **overrides: Any,
) -> ShoalTorchRLEnv:
    """A TorchRL ``EnvBase`` of ``num_envs`` batched envs of ``scenario`` on ``device``.

    ``evader`` / ``pursuers``: policy specs as in :func:`shoal.make.make_env` (``"agent"`` or
    None: a group the learner plays; default: the pursuers learn against ``flee``). ``seed``:
    the first reset's seed (None: fresh entropy). ``overrides``: scenario fields (e.g.
    ``max_steps=60``, ``actions="discrete"``), validated.
    """
    core = make_env(
        scenario, num_envs=num_envs, device=device, evader=evader, pursuers=pursuers, **overrides
    )
    return ShoalTorchRLEnv(core, seed=seed)
