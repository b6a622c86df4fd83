"""Scripted opponents and teams (SPEC 3), and the registry that names them.

Every policy is a plain callable from one team's observations [E, n, D] to that team's actions
([E, n, 2] continuous or [E, n] discrete), built for a :class:`shoal.env.core.TeamContext`.
Users plug in their own callable anywhere a policy is named.
"""

from shoal.policies.evaders import EVADERS, make_evader
from shoal.policies.pursuers import PURSUERS, make_pursuers

__all__ = ["EVADERS", "PURSUERS", "make_evader", "make_pursuers"]
