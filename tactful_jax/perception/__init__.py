"""Perception in JAX: tactile-cloud encoder (c_t), diffusion shape completion, clustering and
identification by pose alignment against the object library."""

from tactful_jax.perception.cluster import Clusters, cluster_points, connected_components
from tactful_jax.perception.data import (
    ObjectBank,
    PartialView,
    ViewConfig,
    make_object_bank,
    poisson_disk_subset,
    random_quat,
    sample_coverage,
    sample_view,
    sample_views,
)
from tactful_jax.perception.diffusion import alpha_sigma, complete, ddim_sample, diffusion_loss, embed
from tactful_jax.perception.identify import (
    Identification,
    IdentifyConfig,
    Library,
    icp,
    identify,
    initial_rotations,
    kabsch,
    make_library,
    point_spacing,
)
from tactful_jax.perception.networks import EMBED_SIZE, CompletionModel, NetworkConfig, normalise
from tactful_jax.perception.train import (
    PerceptionConfig,
    TrainState,
    evaluate,
    init_state,
    initial_params,
    make_train_step,
)

__all__ = [
    "EMBED_SIZE",
    "Clusters",
    "CompletionModel",
    "Identification",
    "IdentifyConfig",
    "Library",
    "NetworkConfig",
    "ObjectBank",
    "PartialView",
    "PerceptionConfig",
    "TrainState",
    "ViewConfig",
    "alpha_sigma",
    "cluster_points",
    "complete",
    "connected_components",
    "ddim_sample",
    "diffusion_loss",
    "embed",
    "evaluate",
    "icp",
    "identify",
    "init_state",
    "initial_params",
    "initial_rotations",
    "kabsch",
    "make_library",
    "make_object_bank",
    "make_train_step",
    "normalise",
    "point_spacing",
    "poisson_disk_subset",
    "random_quat",
    "sample_coverage",
    "sample_view",
    "sample_views",
]
