"""Policy models: spatial encoder (ViT, dilated ResNet-18, geometry, fusion), Mamba and
transformer decoders, action/value heads. See ``svm_jax.models.policy``."""

from svm_jax.models.fusion import Gates
from svm_jax.models.mamba import selective_scan
from svm_jax.models.policy import (
    COMPONENTS,
    Policy,
    PolicyOut,
    build,
    entropy,
    gaussian_log_prob,
)

__all__ = [
    "COMPONENTS",
    "Gates",
    "Policy",
    "PolicyOut",
    "build",
    "entropy",
    "gaussian_log_prob",
    "selective_scan",
]
