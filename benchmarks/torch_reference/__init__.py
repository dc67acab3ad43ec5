"""A plain PyTorch implementation of SAC v1 and v2, the reference jaxsac is tested against."""

from benchmarks.torch_reference.sac import PolicyNetwork, SACv1, SACv2, SoftQNetwork, ValueNetwork

__all__ = ["PolicyNetwork", "SoftQNetwork", "ValueNetwork", "SACv1", "SACv2"]
