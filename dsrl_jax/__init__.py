"""dsrl_jax: distributionally safe reinforcement learning in JAX.

DDPG whose actions pass through a differentiable control-barrier-function QP
shield, with a worst-case disturbance found inside a Wasserstein ball by
projected gradient ascent through the shield and the rollout.
"""

__version__ = "0.1.0"

from dsrl_jax import hyper  # noqa: E402
from dsrl_jax.brax_agents import UnitActionWrapper  # noqa: E402
from dsrl_jax.policy import load_policy, make_actor, make_policy  # noqa: E402
from dsrl_jax.shield_wrapper import ShieldWrapper  # noqa: E402
from dsrl_jax.train import make_train  # noqa: E402

__all__ = ["ShieldWrapper", "UnitActionWrapper", "load_policy", "make_actor", "make_policy",
           "hyper", "make_train"]
