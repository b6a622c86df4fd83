"""Everything that acts: scripted opponents and teams, learned actors, their loaders.

Every policy is a plain callable from one team's observations [E, n, D] to that team's actions
([E, n, 2] continuous or [E, n] discrete), built for a :class:`shoal.env.core.Team`. Users plug
in their own callable anywhere a policy is named; :mod:`shoal.make` resolves names. The scripted
ones are described in docs/environment.md ("Scripted opponents").
"""

from shoal.policies.evaders import EVADERS, HOLDS_POSITION, make_evader
from shoal.policies.pursuers import PURSUERS, make_pursuers

__all__ = ["EVADERS", "HOLDS_POSITION", "PURSUERS", "make_evader", "make_pursuers"]
