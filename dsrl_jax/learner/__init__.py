"""The learner: networks (``networks``), losses (``losses``) and DDPG/TD3 (``ddpg``)."""

from dsrl_jax.learner.ddpg import (
    DDPGConfig,
    DDPGState,
    act,
    ddpg_init,
    ddpg_update,
    explore,
    noise_init,
    polyak,
)
from dsrl_jax.learner.losses import actor_loss, critic_loss
from dsrl_jax.learner.networks import Actor, Critic, QNet, make_networks

__all__ = ["Actor", "Critic", "DDPGConfig", "DDPGState", "QNet", "act", "actor_loss",
           "critic_loss", "ddpg_init", "ddpg_update", "explore", "make_networks", "noise_init",
           "polyak"]
