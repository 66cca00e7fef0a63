"""Policy networks: transformer actor and critic over the observation history."""

from tactful_jax.networks.policy import (
    Actor,
    HistoryTransformer,
    PolicyConfig,
    PolicyNetworks,
    make_policy_networks,
    split_observation,
)

__all__ = ["Actor", "HistoryTransformer", "PolicyConfig", "PolicyNetworks", "make_policy_networks", "split_observation"]
