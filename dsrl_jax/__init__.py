"""dsrl_jax: distributionally safe reinforcement learning in JAX.

DDPG whose actions pass through a differentiable control-barrier-function QP
shield, with a worst-case disturbance found inside a Wasserstein ball by
projected gradient ascent through the shield and the rollout.
"""

__version__ = "0.1.0"
